"""The map builder: an orchard map (GeoJSON) from a recorded drive with RTK GNSS, and its update.

- `settings`  the [mapping] section and the lever arms it takes from [gnss] and [camera]
- `track`     RTK fixes + IMU heading -> the vehicle and camera pose at any frame time
- `observe`   recorded RGB-D frames -> trunk detections (segmenter + width pipeline)
- `fuse`      world-projected detections -> one trunk each: association, fusion, class, review
- `rows`      row direction, row numbers and ids from the geometry
- `coverage`  which objects the drive had in the camera's view (the "driven area")
- `build`     `build_map`: the whole chain; `seetree map build`
- `compare`   a built map against the truth: found, spurious, position and width errors
- `update`    `update_map`: re-estimate a map from a later drive; `seetree map update`
- `plots`     the built map's errors against the truth, as a PNG

docs/mapping.md describes the method and its figures.
"""
