"""FastAPI routers, one module per resource (mounted under /api/v1 by `create_app`)."""
