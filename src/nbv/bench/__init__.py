"""The benchmark harness behind ``nbv bench``."""
