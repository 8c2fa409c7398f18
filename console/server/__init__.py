"""The console's FastAPI application: REST routes, WebSocket streams, token auth and static pages."""
