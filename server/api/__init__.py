"""The HTTP edge: FastAPI app, routers, request/response schemas."""
