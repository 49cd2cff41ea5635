"""``fcpid keys generate``: a deployment's keys (image signing, security access)."""

from __future__ import annotations

import argparse
from pathlib import Path

from workbench.cli.common import out, output_directory


def cmd_keys_generate(args: argparse.Namespace) -> int:
    from host.keys import KeyMaterial, write_keys

    keys = KeyMaterial.generate()
    paths = write_keys(Path(args.directory), keys)
    out.print(f"wrote {', '.join(str(p) for p in paths.values())} (mode 0600); signing key "
              f"{keys.fingerprint}")
    out.print(f"provision a drive: fcpid sim --provision {args.directory} …; flash it: "
              f"fcpid flash IMAGE --keys {args.directory} … (or FCPID_KEYS={args.directory})")
    return 0


def add_parser(verbs: argparse._SubParsersAction) -> None:
    keys = verbs.add_parser("keys", help="deployment keys (image signing, security access)")
    keys_verbs = keys.add_subparsers(dest="keys_verb", required=True, metavar="ACTION")
    generate = keys_verbs.add_parser("generate", help="new keys: DIR/signing.key, "
                                     "DIR/signing.pub, DIR/access.secret (mode 0600)")
    generate.add_argument("directory", type=output_directory,
                          help="directory to create them in (never overwritten)")
    generate.set_defaults(func=cmd_keys_generate)
