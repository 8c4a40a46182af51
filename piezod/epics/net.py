"""Where the IOC's Channel Access and pvAccess servers listen and whom they tell: loopback unless
the site says otherwise (docs/epics.md#the-network). EPICS reads these variables when its
libraries start (the IOC's iocInit, a client's first context), so they are set before."""

from __future__ import annotations

from collections.abc import MutableMapping

# Loopback for everything a server binds, beacons to, or a client searches: never a broadcast on
# another interface. A variable the environment already sets is the site's and is left alone.
LOOPBACK = {
    "EPICS_CA_ADDR_LIST": "127.0.0.1",
    "EPICS_CA_AUTO_ADDR_LIST": "NO",
    "EPICS_CAS_INTF_ADDR_LIST": "127.0.0.1",
    "EPICS_CAS_BEACON_ADDR_LIST": "127.0.0.1",
    "EPICS_CAS_AUTO_BEACON_ADDR_LIST": "NO",
    "EPICS_PVA_ADDR_LIST": "127.0.0.1",
    "EPICS_PVA_AUTO_ADDR_LIST": "NO",
    "EPICS_PVAS_INTF_ADDR_LIST": "127.0.0.1",
    "EPICS_PVAS_BEACON_ADDR_LIST": "127.0.0.1",
    "EPICS_PVAS_AUTO_BEACON_ADDR_LIST": "NO",
}


def loopback_defaults(environ: MutableMapping[str, str]) -> dict[str, str]:
    """Fill in LOOPBACK for each variable environ does not set; returns what it set."""
    added = {k: v for k, v in LOOPBACK.items() if k not in environ}
    environ.update(added)
    return added


def ports_env(ca_server_port: int, ca_repeater_port: int, pva_server_port: int, pva_broadcast_port: int,
              interface: str = "127.0.0.1") -> dict[str, str]:
    """A complete set of EPICS network variables for one IOC and its clients: the given ports on
    the given interface only (the tests: a loopback IOC of their own per test)."""
    env = {k: (interface if v == "127.0.0.1" else v) for k, v in LOOPBACK.items()}
    env.update({
        "EPICS_CA_SERVER_PORT": str(ca_server_port),
        "EPICS_CA_REPEATER_PORT": str(ca_repeater_port),
        "EPICS_PVA_SERVER_PORT": str(pva_server_port),
        "EPICS_PVAS_SERVER_PORT": str(pva_server_port),
        "EPICS_PVA_BROADCAST_PORT": str(pva_broadcast_port),
        "EPICS_PVAS_BROADCAST_PORT": str(pva_broadcast_port),
    })
    return env
