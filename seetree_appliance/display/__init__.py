"""The tablet pages and the tuning tools, served by the appliance's HTTP server (outputs/status_http.py).

- `server.py`: `Display.register(http_server)` adds the pages, the static assets, the map,
  the camera view and the controls; `tuning.py` and `test_mode.py` add their own routes.
- `web.py`: the pairing token, JSON bodies, static files (every asset is in `static/`: the
  pages work with no network beyond the appliance).
- `context.py`: what the routes read and drive (the hub, the map, the config, the filter loop).
"""
