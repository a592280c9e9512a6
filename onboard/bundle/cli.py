"""``python -m onboard.bundle verify|install|rollback``: the truck's side of a flash (what `coophaul flash` runs
over ssh), and a rollback by hand."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from onboard.bundle.format import BundleError, verify_bundle
from onboard.bundle.install import FLEET_KEY_NAME, PUB_NAME, TRUCK_NAME, install_bundle, rollback
from onboard.contract.observation import LAYOUT_VERSION
from onboard.errors import CoophaulError


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m onboard.bundle",
        description="Verify and install signed coophaul bundles on a truck (what `coophaul flash` runs remotely). "
        "A bundle is installed only if its signature and hashes verify and it is meant for this truck, site "
        "and observation layout; an interrupted install leaves the previous version active.",
    )
    sub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    for name, text in (("verify", "check a bundle, install nothing"), ("install", "verify, copy and activate")):
        a = sub.add_parser(name, help=text)
        a.add_argument("bundle", type=Path, metavar="BUNDLE", help="bundle directory")
        if name == "install":
            a.add_argument("--root", type=Path, required=True, help="the truck's bundle root (holds current)")
        a.add_argument("--truck", type=int, required=True, help="this truck's id")
        a.add_argument("--pub", type=Path, required=True, help="Ed25519 public key (signing.pub)")
        a.add_argument("--site-sha256", required=True,
                       help="sha256 of this truck's site, as `coophaul site validate SITE` prints it")
        a.add_argument("--layout-version", type=int, default=LAYOUT_VERSION,
                       help=f"observation layout this runtime encodes (default {LAYOUT_VERSION})")
        if name == "install":
            a.add_argument("--provision-pub", action="store_true",
                           help=f"also make --pub ROOT/{PUB_NAME} (the key the runtime verifies with) where the "
                           "root has none; a different one there is refused, nothing installed")
            a.add_argument("--replace-pub", action="store_true",
                           help=f"with --provision-pub: replace a ROOT/{PUB_NAME} that holds another key (the "
                           "previous bundle, signed with it, stops verifying)")
            a.add_argument("--reassign", action="store_true",
                           help=f"install for --truck on a root whose {TRUCK_NAME} names another truck (the root "
                           "becomes that truck's); without it such a root is refused")
            a.add_argument("--fleet-key", type=Path, metavar="KEYFILE",
                           help=f"also make this MAVLink signing key ROOT/{FLEET_KEY_NAME} (mode 0600), the key the "
                           "runtime signs with over --link mavlink")
        a.add_argument("--json", action="store_true", help="print the result as one JSON line")
    r = sub.add_parser("rollback", help="make the previous bundle current again (a second rollback undoes it)")
    r.add_argument("--root", type=Path, required=True, help="the truck's bundle root (holds current)")
    r.add_argument("--json", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.action == "rollback":
            result: dict[str, Any] = {"current": rollback(args.root)}
            text = f"rolled back: current is {result['current']}"
        elif args.action == "verify":
            info = verify_bundle(args.bundle, args.pub, args.truck, args.site_sha256, args.layout_version)
            result = {"bundle_id": info.bundle_id, "model": str(info.model), "site": info.site}
            text = f"{args.bundle}: ok (bundle {info.bundle_id}, truck {args.truck}, site {info.site})"
        else:
            if args.replace_pub and not args.provision_pub:
                raise BundleError("--replace-pub: only with --provision-pub")
            res = install_bundle(args.bundle, args.root, args.truck, args.pub, args.site_sha256, args.layout_version,
                                 provision_pub=args.provision_pub, replace_pub=args.replace_pub,
                                 fleet_key=args.fleet_key, reassign=args.reassign)
            result = res.as_json()
            text = (f"bundle {res.bundle_id} already current at {args.root}" if res.unchanged else
                    f"installed bundle {res.bundle_id} at {args.root}/current (previous: {res.previous or 'none'})")
            if res.pub_written:
                text += f"; wrote {args.root / PUB_NAME}"
            if res.fleet_key_written:
                text += f"; wrote {args.root / FLEET_KEY_NAME}"
    except CoophaulError as exc:
        print(f"onboard.bundle {args.action}: error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(result) if args.json else text)
    return 0
