"""The digital twin: scene files, ray-cast renderer, axis plants and virtual stage, twin rig,
twin camera, virtual axis, and the emulated rig (real drivers against the device emulators)."""
