"""CiA 402 stage drive: object dictionary (objects.py, stage_drive.eds, PROTOCOL.md) and emulator."""
