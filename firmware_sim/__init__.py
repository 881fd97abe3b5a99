"""firmware_sim: the three actuators' firmware on a CAN bus, with the paper's dynamic model.

Not built yet (issue 4); the package exists so the layout shows where it goes.
"""
