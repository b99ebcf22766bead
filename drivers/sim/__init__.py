"""Simulated hardware: real transports (Modbus TCP servers on localhost, a pty serial device),
the same wire protocols as the real devices, and a virtual world that holds the physical truth.

The truth here (part deviations, gantry installation errors, sensor noise) is written
independently of ``cellctl``'s compensation and evaluation code, so that tests measure accuracy
instead of echoing it.
"""
