"""``uwb-gateway view``: a live view of one or many gateways in the browser.

:mod:`gateway.view.model` keeps, per gateway, the newest pose, the health from its
status, its body geometry (from the ``info`` queryable) and its liveliness, and turns
them into the small JSON frames the page draws. :mod:`gateway.view.server` subscribes
through :mod:`gateway.client`, serves the page (``static/``, shipped in the package: no
CDN) on loopback and pushes those frames by Server-Sent Events at display rate. See
``docs/view.md``.
"""
