"""nmpc-testbed: networked model-predictive control across an impaired Linux bridge."""

__version__ = "0.1.0"
