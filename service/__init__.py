"""lowfc: coronagraphic low-order wavefront control from the science camera.

``lowfc.clients`` is the client library an RTC machine installs alone (``pip install lowfc``);
the rest is the service (``pip install "lowfc[service]"``).
"""

__version__ = "0.1.0"


def main() -> None:
    """The ``lowfc`` command; without the service's packages, one line that says how to install them."""
    import sys

    try:
        from .cli import app
    except ModuleNotFoundError as e:
        sys.stderr.write(f"error: the lowfc command needs the service's packages ({e.name} is missing): "
                         "pip install 'lowfc[service]'\n")
        raise SystemExit(2) from None
    app()
