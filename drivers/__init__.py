"""Hardware behind small interfaces: axes, camera, trigger, rig kinematics.

``drivers.rig.Rig`` is what the inspection procedure drives. Three implementations: real
hardware (``drivers.axes_rig.AxesRig`` over the drivers here), the emulated rig (the same drivers
talking to the device emulators of ``firmware_protocols`` on virtual buses) and the pure twin,
both in the ``twin`` package and reached only through ``drivers.factory``'s registry.
"""
