"""The controller node: commutation, control laws and estimators behind a CAN node.

Control laws (:mod:`drive_hil.controller.laws`) are small stages with ``reset()`` that know
nothing of the bus; :mod:`drive_hil.controller.node` feeds them decoded sensor frames and sends
the commands.
"""
