"""``python -m ballplate.lab.netns zenoh-echo|zenoh-ping|cleanup ...``: the probes' command line (:func:`.tools.main`),
started by string argv inside namespaces."""
from .tools import main

if __name__ == "__main__":
    raise SystemExit(main())
