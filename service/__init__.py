"""lowfc: coronagraphic low-order wavefront control from the science camera."""

__version__ = "0.1.0"
