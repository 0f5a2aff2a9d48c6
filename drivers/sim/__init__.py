"""The digital twin: scene files, ray-cast renderer, virtual stage (axis plants), twin rig."""
