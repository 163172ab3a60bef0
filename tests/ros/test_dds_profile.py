"""config/fastdds_localhost.xml keeps a node's DDS sockets on loopback, and nodes still talk.

Two real processes (a talker and a listener) run with the profile selected the way `mof sim` and
scripts/env.sh select it (`mof_ros.dds_profile.with_loopback_profile`). The listener must receive
the talker's messages, and the talker's UDP sockets (read from /proc, so no `ss` is needed) must
be bound to 127.0.0.1: with ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT all of them; with
LOCALHOST (what env.sh exports) every listening one, i.e. every socket on a fixed DDS port
(below the kernel's ephemeral range: rmw_fastrtps's own send-only transport binds ephemeral ports
on the other interfaces).
"""

from __future__ import annotations

import os
import socket
import struct
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from mof_ros.dds_profile import PROFILE_ENV_VARS, loopback_profile, with_loopback_profile
from mof_ros.processes import stop_process

pytestmark = pytest.mark.ros

_TALKER = """
import rclpy
from std_msgs.msg import String
rclpy.init()
node = rclpy.create_node("mof_test_talker")
pub = node.create_publisher(String, "/mof_test/chatter", 10)
node.create_timer(0.05, lambda: pub.publish(String(data="hello")))
print("talking", flush=True)
rclpy.spin(node)
"""
_LISTENER = """
import rclpy
from std_msgs.msg import String
rclpy.init()
node = rclpy.create_node("mof_test_listener")
got = []
node.create_subscription(String, "/mof_test/chatter", lambda m: got.append(m.data), 10)
while len(got) < 5:
    rclpy.spin_once(node, timeout_sec=0.1)
print("received", got[-1], flush=True)
"""
_EPHEMERAL_LOW = int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])


def udp_sockets(pid: int) -> list[tuple[str, int]]:
    """(address, port) of every UDP (v4 and v6) socket the process holds."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            link = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if link.startswith("socket:["):
            inodes.add(int(link[8:-1]))
    out = []
    for table, family in (("udp", socket.AF_INET), ("udp6", socket.AF_INET6)):
        for line in Path(f"/proc/{pid}/net/{table}").read_text().splitlines()[1:]:
            fields = line.split()
            if int(fields[9]) not in inodes:
                continue
            addr_hex, port_hex = fields[1].split(":")
            raw = bytes.fromhex(addr_hex)
            # /proc prints the address as host-order 32-bit words
            packed = b"".join(struct.pack("<I", struct.unpack(">I", raw[i:i + 4])[0]) for i in range(0, len(raw), 4))
            out.append((socket.inet_ntop(family, packed), int(port_hex, 16)))
    return out


def test_profile_whitelists_loopback_and_has_no_multicast() -> None:
    root = ET.parse(loopback_profile()).getroot()
    ns = {"f": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}
    udp = [t for t in root.iterfind(".//f:transport_descriptor", ns) if t.findtext("f:type", namespaces=ns) == "UDPv4"]
    assert len(udp) == 1
    assert [a.text for a in udp[0].iterfind("f:interfaceWhiteList/f:address", ns)] == ["127.0.0.1"]
    participant = root.find(".//f:participant[@is_default_profile='true']", ns)
    assert participant is not None
    assert participant.findtext("f:rtps/f:useBuiltinTransports", namespaces=ns) == "false"
    assert participant.find(".//f:metatrafficMulticastLocatorList", ns) is None
    assert participant.find(".//f:metatrafficUnicastLocatorList/f:locator/f:udpv4", ns) is not None
    assert [a.text for a in participant.iterfind(".//f:initialPeersList//f:address", ns)] == ["127.0.0.1"]


def test_a_profile_the_user_set_is_kept() -> None:
    env = with_loopback_profile({"PATH": "/bin"})
    assert all(env[v] == str(loopback_profile()) for v in PROFILE_ENV_VARS)
    mine = with_loopback_profile({"FASTRTPS_DEFAULT_PROFILES_FILE": "/etc/my_dds.xml"})
    assert all(mine[v] == "/etc/my_dds.xml" for v in PROFILE_ENV_VARS)


@pytest.mark.parametrize("discovery_range", ["LOCALHOST", "SYSTEM_DEFAULT"])
def test_nodes_with_the_profile_talk_and_bind_only_loopback(ros_env: dict[str, str], discovery_range: str,
                                                            tmp_path: Path) -> None:
    env = with_loopback_profile({k: v for k, v in ros_env.items() if k not in PROFILE_ENV_VARS})
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = discovery_range
    talker = subprocess.Popen([sys.executable, "-c", _TALKER], env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True)
    try:
        assert talker.stdout is not None and talker.stdout.readline().strip() == "talking"
        listener = subprocess.run([sys.executable, "-c", _LISTENER], env=env, capture_output=True, text=True,
                                  timeout=60)
        assert listener.returncode == 0 and "received hello" in listener.stdout, listener.stderr[-2000:]
        sockets = udp_sockets(talker.pid)
        domain_port = 7400 + 250 * int(env["ROS_DOMAIN_ID"])
        assert any(domain_port <= port < domain_port + 250 for _, port in sockets), sockets  # DDS is on UDP
        if discovery_range == "SYSTEM_DEFAULT":
            off_loopback = [s for s in sockets if not s[0].startswith("127.")]
        else:
            off_loopback = [s for s in sockets if not s[0].startswith("127.") and s[1] < _EPHEMERAL_LOW]
        assert not off_loopback, f"sockets off loopback: {off_loopback} (all: {sockets})"
    finally:
        stop_process(talker)
