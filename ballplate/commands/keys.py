"""``ballplate keys [--json] [--namespace NS]``: every key expression with its schema, publisher and rate."""
from __future__ import annotations

import json


def register(sub) -> None:
    p = sub.add_parser("keys", help="list every key expression with its schema, publisher and rate")
    p.add_argument("--json", action="store_true", help="print a JSON list")
    p.add_argument("--namespace", default="ballplate")
    p.set_defaults(func=run)


def run(args) -> int:
    from ballplate.cli import UserError
    from ballplate_common.keys import key_table

    ns = args.namespace
    if not ns or any(not c or c != c.strip() or set(c) & set("*$#?") for c in ns.split("/")):
        raise UserError(f"--namespace {ns!r} is not a key expression prefix (non-empty chunks separated by '/', "
                        "no wildcards '*', '$', '#', '?')")

    table = key_table(args.namespace)
    if args.json:
        print(json.dumps(table, indent=2))
    else:
        for row in table:
            print(f"{row['key']:<40} {row['schema']:<22} {row['publisher']:<12} {row['rate']}")
    return 0
