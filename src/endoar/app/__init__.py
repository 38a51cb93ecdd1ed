"""Browser UI for live AR on the digital twin (`endoar serve`): FastAPI + WebSocket.

Only this subpackage imports FastAPI; import `endoar.app.server` / `endoar.app.session` directly
(this module imports nothing heavy).
"""

__all__ = ["server", "session"]
