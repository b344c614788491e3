"""mpp-env: replay logged driving scenarios with MultiPath++ forecast observations."""

__version__ = "0.1.0"
