"""CANopen CiA 402 over python-can, both sides of the wire (see docs/can.md).

Modules: :mod:`drivers.spec`, :mod:`drivers.codec`, :mod:`drivers.cia402`, :mod:`drivers.load`,
:mod:`drivers.bus`, :mod:`drivers.master`, :mod:`drivers.drive`, :mod:`drivers.fake`,
:mod:`drivers.demo`, :mod:`drivers.errors`. Never imports ``rover_hil`` or ``sim_backend``.
"""
