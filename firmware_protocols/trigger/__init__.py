"""The camera trigger board's serial protocol (PROTOCOL.md), its framing and its emulator."""
