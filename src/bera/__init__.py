"""bera: test-time backdoor erasure for robot policies, and a PyBullet benchmark to measure it."""

__version__ = "0.1.0"
