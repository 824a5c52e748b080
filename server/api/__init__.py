"""HTTP/WebSocket routers, one per concern."""
