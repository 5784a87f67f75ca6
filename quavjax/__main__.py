"""``python -m quavjax``: the same Hydra app as the ``quavjax`` console script."""

from quavjax.app.cli import main

if __name__ == "__main__":
    main()
