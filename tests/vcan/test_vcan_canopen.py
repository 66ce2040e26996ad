"""The ``canopen`` library as a foreign master over SocketCAN (marker ``vcan``).

Not our master: python-canopen's own SDO client on its own python-can socketcan bus, as a
commissioning tool on the rover would be, reads and writes a drive of the drive side
(drivers.fake over drivers.bus on vcan0). Object values come from the drive's EDS and spec.
"""

from __future__ import annotations

import canopen
import pytest
from canopen.sdo.exceptions import SdoAbortedError

from drivers.bus import open_bus
from drivers.demo import wheels_actuators
from drivers.fake import FakeDrives, eds_for
from drivers.spec import BusSpec

pytestmark = pytest.mark.vcan

MODE_CST, MODE_CSP = 10, 8


def test_canopen_master_reads_device_type_and_mode_of_a_drive_over_socketcan():
    acts = wheels_actuators()
    wheel, steer = acts[0], next(a for a in acts if a.mode == "csp")
    with open_bus(BusSpec("wheels", "socketcan", "vcan0")) as bus:
        drives = FakeDrives(bus, acts).start()
        net = canopen.Network()
        try:
            net.connect(interface="socketcan", channel="vcan0", receive_own_messages=False)
            nodes = {}
            for a in (wheel, steer):
                node = canopen.RemoteNode(a.node_id, str(eds_for(a)))
                node.sdo.RESPONSE_TIMEOUT = 10.0  # generous: the VM is slow
                net.add_node(node)
                nodes[a.node_id] = node
            for a in (wheel, steer):
                node = nodes[a.node_id]
                expected = node.object_dictionary[0x1000].default
                assert expected  # (the EDS gives a CiA 402 device type)
                assert int.from_bytes(node.sdo.upload(0x1000, 0), "little") == expected
                assert node.sdo[0x1000].raw == expected
                assert node.sdo[0x6060].raw == a.mode_code
            n1 = nodes[wheel.node_id]
            n1.sdo[0x6060].raw = MODE_CST  # its own mode: accepted
            assert n1.sdo[0x6060].raw == MODE_CST
            with pytest.raises(SdoAbortedError):
                n1.sdo[0x6060].raw = MODE_CSP  # a CST drive refuses another mode
            assert n1.sdo[0x6060].raw == MODE_CST
            assert wheel.mode_code == MODE_CST and steer.mode_code == MODE_CSP
        finally:
            net.disconnect()
            drives.stop()
