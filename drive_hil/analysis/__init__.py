"""Timing analysis of CAN logs: exact frame lengths, measured timing, analytical WCRT."""
