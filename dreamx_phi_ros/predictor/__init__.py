"""The predictor node and its pure core: plan assembly, validation, batching and output building.

Only ``node`` and ``client`` import rclpy; every other module here is plain Python and numpy, so
tests exercise the logic directly.
"""
