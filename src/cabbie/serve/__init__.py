"""Serve a trained run: an HTTP API for routes (``app``), the service behind it (``service``),
its request and response models (``schemas``) and a map page (``static/``)."""
