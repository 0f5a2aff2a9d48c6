"""Hardware behind small interfaces: axes, camera, trigger, rig kinematics; and the sim twin.

``drivers.rig.Rig`` is what the inspection procedure drives. Three implementations:
the pure twin (``drivers.sim``), the emulated rig (real drivers talking to the device
emulators of ``firmware_protocols`` on virtual buses), and real hardware (same drivers).
"""
