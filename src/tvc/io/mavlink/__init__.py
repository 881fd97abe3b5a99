"""Adapter: the thruster as a MAVLink Gimbal Protocol v2 gimbal device, split as ArduPilot splits its mount
(``AP_Mount.cpp`` the frontend, ``AP_Mount_Backend.cpp`` the shared backend, one file per job):

- ``device``: the frontend (``GimbalDevice``, a ``Worker``): the thread, the schedule (output first, input
  bounded per cycle), the dispatch of each message to its part, the counters;
- ``backend``: what the parts share (protocol object, link, counters, clock, addressing, refusal log);
- ``link``: UDP one datagram at a time with bounded peers, or a tcp/serial stream;
- ``signing``: the key, the unsigned-frame policy, the persisted timestamp;
- ``attitude_in``: GIMBAL_DEVICE_SET_ATTITUDE → setpoints, AUTOPILOT_STATE_FOR_GIMBAL_DEVICE → the heading;
- ``attitude_out``: HEARTBEAT, GIMBAL_DEVICE_INFORMATION, GIMBAL_DEVICE_ATTITUDE_STATUS;
- ``commands``: COMMAND_LONG and COMMAND_INT;
- ``params``: the parameter protocol;
- ``statustext``: what is told to a pilot, and how often;
- ``shim``: every reach into pymavlink's internals (tested against the pinned version).

Within ``tvc`` only ``tvc.io`` imports pymavlink.
"""
