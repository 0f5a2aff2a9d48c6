"""Modbus rotary-stage controller: register map (registers.py, REGISTERS.md) and emulator."""
