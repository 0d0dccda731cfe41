"""sarmesh: masterless middleware for heterogeneous search-and-rescue robot fleets."""

__version__ = "0.1.0"
