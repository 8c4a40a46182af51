"""piezod-panel: an operator panel in the browser (docs/panel.md).

A small Starlette app (served by uvicorn) that reaches one or more daemons through piezod.client
with the credential it was started with, and serves one dependency-free page: every axis's
state, a live decimated plot, its faults, estop/hold/reset, a standard trajectory, the last runs.
"""
