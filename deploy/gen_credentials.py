#!/usr/bin/env python3
"""Generate the secured router configuration and per-service credentials for a deployment.

    python deploy/gen_credentials.py [OUT_DIR]          # default deploy/secure/generated
    python deploy/gen_credentials.py --template         # rewrite deploy/secure/router.json5 (no secrets)
    python deploy/gen_credentials.py --check            # exit 1 if deploy/secure/router.json5 is stale

OUT_DIR receives ``router.json5`` (Zenoh router config: usrpwd auth + access control generated from
``ballplate_common/keys.py``), ``users.txt`` (the router's password dictionary) and ``<service>.env``
(``BALLPLATE_ZENOH_USER`` / ``BALLPLATE_ZENOH_PASSWORD``), all 0600 except router.json5.
``deploy/secure/docker-compose.secure.yml`` mounts them into the containers. The library behind this
script is ``ballplate.security`` (the launcher uses it directly for a secured local stack).
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from ballplate import security

HERE = Path(__file__).resolve().parent
TEMPLATE = HERE / "secure" / "router.json5"


def template_text(namespace: str) -> str:
    return security.render_json5(
        security.router_config(security.identities(namespace), security.CONTAINER_DICTIONARY, namespace),
        security.HEADER)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("out", nargs="?", default=str(HERE / "secure" / "generated"),
                   help="output directory (default: deploy/secure/generated)")
    p.add_argument("--namespace", default="ballplate")
    p.add_argument("--listen", action="append", help="router endpoint(s) (default tcp/0.0.0.0:7447)")
    p.add_argument("--dictionary-path", default=security.CONTAINER_DICTIONARY,
                   help="users.txt as the router sees it (default %(default)s, the compose mount); "
                        "'local' for the file written into OUT_DIR")
    p.add_argument("--owner", type=int, metavar="UID",
                   help="chown users.txt to UID (the router container's user, 10001 in deploy/Dockerfile)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--template", action="store_true", help="rewrite deploy/secure/router.json5 and exit")
    g.add_argument("--check", action="store_true", help="fail if deploy/secure/router.json5 is stale")
    a = p.parse_args(argv)
    if a.template:
        TEMPLATE.write_text(template_text(a.namespace))
        print(f"wrote {TEMPLATE}")
        return 0
    if a.check:
        if not TEMPLATE.exists() or TEMPLATE.read_text() != template_text(a.namespace):
            print(f"{TEMPLATE} is stale: run python deploy/gen_credentials.py --template", file=sys.stderr)
            return 1
        print(f"{TEMPLATE} is up to date")
        return 0
    st = security.write_secure_config(
        a.out, namespace=a.namespace, listen=a.listen or ["tcp/0.0.0.0:7447"],
        dictionary_path=None if a.dictionary_path == "local" else a.dictionary_path)
    if a.owner is not None:
        os.chown(st.dictionary_file, a.owner, -1)
    print(f"wrote {st.router_config_file}, {st.dictionary_file} and "
          f"{', '.join(f'{n}.env' for n in st.passwords)} in {st.directory}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
