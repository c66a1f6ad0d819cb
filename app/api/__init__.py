"""HTTP routers and the WebSocket; thin: parse, authenticate, call a service, shape the response."""
