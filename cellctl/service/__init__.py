"""The FastAPI cell service: :func:`cellctl.service.app.create_app`, ``cellctl serve`` and
``cellctl sim`` (:mod:`cellctl.service.runner`, parsers in :mod:`cellctl.service.cli`).
REST contract: docs/rest-api.md. Kept empty so that the CLI's parsers import no web stack."""
