"""``python -m companion.io.mqtt sign|verify --key FILE JSON``: sign a ground-link command, or check one."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

from companion.errors import CommandRejected, GroundLinkError
from companion.io.mqtt.commands import load_command_key, parse_command, sign_command


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m companion.io.mqtt sign|verify --key FILE JSON``: sign a command, or check one."""
    ap = argparse.ArgumentParser(prog="python -m companion.io.mqtt",
                                 description="Sign a ground-link command, or check a signed one.")
    sub = ap.add_subparsers(dest="action", required=True)
    sp = sub.add_parser("sign", help="print the command with ts, nonce and sig added")
    vp = sub.add_parser("verify", help="check a signed command's signature, shape and age")
    for p in (sp, vp):
        p.add_argument("--key", required=True, help="the command key file (mode 0600)")
    sp.add_argument("command", help='the command as JSON, e.g. \'{"cmd": "abort", "reason": "test"}\'')
    vp.add_argument("payload", help="the signed command as sent")
    vp.add_argument("--max-age", type=float, default=30.0, help="replay window, s (default 30)")
    args = ap.parse_args(argv)
    try:
        key = load_command_key(args.key, "--key")
        if args.action == "sign":
            try:
                doc = json.loads(args.command)
            except ValueError as e:
                raise CommandRejected(f"not JSON: {e}", "malformed") from None
            if not isinstance(doc, dict):
                raise CommandRejected("not a JSON object", "malformed")
            sys.stdout.write(sign_command(doc, key).decode() + "\n")
        else:
            cmd = parse_command(args.payload.encode(), max_bytes=len(args.payload.encode()), key=key,
                                max_age_s=args.max_age)
            sys.stdout.write(f"ok: {cmd.cmd}, ts {cmd.ts}, nonce {cmd.nonce}\n")
    except GroundLinkError as e:
        sys.stderr.write(f"{ap.prog} {args.action}: {e}\n")
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
