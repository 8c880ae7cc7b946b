"""hzd-pin: hybrid-zero-dynamics running gaits for a planar five-link biped on compliant and rigid ground."""

__version__ = "0.1.0"
