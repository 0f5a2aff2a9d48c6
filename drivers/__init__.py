"""Hardware behind small interfaces: axes, camera, trigger, rig kinematics.

``drivers.rig.Rig`` is what the inspection procedure drives. Three implementations: real
hardware (``drivers.axes_rig.AxesRig`` over the drivers here), the emulated rig (the same drivers
talking to the device emulators of ``firmware_protocols`` on virtual buses,
``daemon/emulated_rig.py``) and the pure twin (``twin``), both wired by the composition root
``daemon/composition.py``. Nothing here imports the twin or the daemon.
"""
