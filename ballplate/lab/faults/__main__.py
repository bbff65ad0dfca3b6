"""``python -m ballplate.lab.faults flood ...``: the flood's command line (:func:`.flood.main`)."""
from .flood import main

if __name__ == "__main__":
    raise SystemExit(main())
