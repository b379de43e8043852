"""The prior server's HTTP API: app, model registry, the web page and its robot model."""
