"""firmware_sim: the three actuators' firmware on a CAN bus, with the paper's dynamic model.

``sim.Simulator`` is pure (frames in, frames out, time as an argument): three ``firmware.ActuatorFirmware``
state machines on one ``plant.Plant``. ``runner.SimRunner`` puts it on any python-can bus, paced to the
monotonic clock; ``offline.run_offline`` runs it as fast as possible. ``python -m firmware_sim`` or
``tvc sim`` start it as a process.
"""
