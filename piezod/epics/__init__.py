"""piezod on EPICS: ``piezod-ioc`` serves each axis as process variables of a real IOC
(pythonSoftIOC: EPICS base's IOC core, Channel Access and pvAccess), driven through
piezod.client. docs/epics.md is the guide.

moves.py (pure: a put's checks, a move's run, DMOV), net.py (the EPICS network variables),
link.py (the daemon side of an axis), ioc.py (the records), cli.py (the entry point).
Only ioc.py and cli.py import softioc (the optional ``epics`` extra)."""
