"""Device drivers: one module per sensor, each run by a `SensorThread` (sensors/thread.py).

Drivers know nothing of the filter. They read, stamp at receipt (monotonic clock) and hand
frozen samples (sensors/samples.py) to whoever owns the queue.
"""
