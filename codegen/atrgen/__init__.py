"""atrgen: NMPC problems in Python -> standalone Rust PANOC solver crates with a TCP/JSON server."""

__version__ = "0.1.0"
