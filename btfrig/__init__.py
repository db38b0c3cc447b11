"""btfrig: control, acquisition and processing for a BTF measurement rig."""

__version__ = "0.1.0"
