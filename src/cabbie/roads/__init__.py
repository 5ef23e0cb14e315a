"""Road networks, GPS matched onto them, and traffic per road segment (``cabbie roads``,
``cabbie match``)."""
