"""The GRAFT lab console: the `graft` CLI, the web server, the viser scene and the run manager."""
