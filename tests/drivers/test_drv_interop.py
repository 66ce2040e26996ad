"""Interoperability with an independent CANopen implementation: the ``canopen`` library."""

from __future__ import annotations

import time
import uuid

import canopen
import pytest

from drivers.bus import open_bus
from drivers.demo import arm_actuators, wheels_actuators
from drivers.fake import EDS_DIR, FakeDrives, eds_for
from drivers.master import DriveBus
from drivers.spec import BusSpec


@pytest.fixture
def channel():
    return f"interop-{uuid.uuid4().hex}"


@pytest.fixture
def canopen_network(channel):
    net = canopen.Network()
    net.NOTIFIER_CYCLE = 0.05  # quick teardown
    net.connect(interface="virtual", channel=channel, receive_own_messages=False)
    yield net
    net.disconnect()


def test_canopen_master_talks_to_our_drive(channel, canopen_network):
    spec = BusSpec("arm", "virtual", channel)
    with open_bus(spec) as bus:
        fake = FakeDrives(bus, arm_actuators()[:3]).start()
        try:
            node = canopen_network.add_node(2, str(eds_for(arm_actuators()[1])))
            node.sdo.RESPONSE_TIMEOUT = 1.0
            # heartbeat: boot-up / pre-operational as seen by canopen's NMT master
            node.nmt.wait_for_heartbeat(timeout=1.0)
            assert node.nmt.state == "PRE-OPERATIONAL"
            assert node.sdo[0x1000].raw == 0x00020192
            assert node.sdo[0x1018][2].raw == 0x402
            assert node.sdo[0x6060].raw == 10
            assert node.sdo[0x6076].raw == 180  # mNm, from the actuator spec
            node.sdo[0x1017].raw = 10
            assert node.sdo[0x1017].raw == 10
            assert fake.server.nodes[2].get(0x1017) == 10
            node.sdo[0x1016][1].raw = (0x7F << 16) | 80
            assert fake.server.nodes[2].get(0x1016, 1) == 0x7F0050
            with pytest.raises(canopen.SdoAbortedError) as ei:
                node.sdo[0x6041].raw = 0
            assert ei.value.code == 0x06010002  # read-only
            with pytest.raises(canopen.SdoAbortedError) as ei:
                node.sdo[0x6060].raw = 8  # a CST drive refuses CSP
            assert ei.value.code == 0x06090030
            # NMT by canopen: our node follows and its heartbeat says so
            node.nmt.state = "OPERATIONAL"
            t0 = time.monotonic()
            while not fake.server.nodes[2].operational and time.monotonic() - t0 < 1:
                time.sleep(0.005)
            node.nmt.wait_for_heartbeat(timeout=1.0)
            assert node.nmt.state == "OPERATIONAL"
        finally:
            fake.stop()


def test_our_master_configures_a_canopen_local_node(channel, canopen_network):
    act = wheels_actuators()[5]  # node 6, CSP, TPDO2 every 5
    local = canopen.LocalNode(act.node_id, str(eds_for(act)))
    canopen_network.add_node(local)
    spec = BusSpec("wheels", "virtual", channel)
    with DriveBus(spec, [act], EDS_DIR, sdo_timeout_s=1.0) as master:
        master.configure()
    assert local.sdo[0x6060].raw == 8
    assert local.sdo[0x1017].raw == 20
    assert local.sdo[0x1016][1].raw == (0x7F << 16) | 50
    assert local.sdo[0x6007].raw == 3
    assert local.sdo[0x1600][2].raw == 0x607A0020
    assert local.sdo[0x1801][2].raw == 5
    assert local.sdo[0x1800][1].raw == 0x186
    t0 = time.monotonic()
    while local.nmt.state != "OPERATIONAL" and time.monotonic() - t0 < 1:
        time.sleep(0.005)
    assert local.nmt.state == "OPERATIONAL"
