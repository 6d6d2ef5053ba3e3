"""The web console: static files (plain ES modules, no build step) served by the server itself at ``/``.

Nothing is fetched from a CDN: every asset is in ``static/`` and ships as package data. The page logs in
with a bearer token (kept in the tab's sessionStorage only) and talks to the same HTTP API as any client.
"""

from server.console.routes import mount_console

__all__ = ["mount_console"]
