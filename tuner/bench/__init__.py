"""Benchmarks of the tuner (timing and sample efficiency); each returns a JSON-able dict."""
