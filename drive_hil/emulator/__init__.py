"""The plant emulator: motor, inverter, sensors and load behind a CAN node.

``drive_hil.emulator.plant`` holds the pure dynamics; :mod:`drive_hil.emulator.node` wraps them
as the process that publishes sensor frames and applies voltage commands.
"""
