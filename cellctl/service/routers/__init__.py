"""Thin routers of the REST API; state lives in ``request.app.state``."""
