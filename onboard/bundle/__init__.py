"""Signed model bundles: the format and its verification (:mod:`.format`), the install on a truck and
rollback (:mod:`.install`), and the truck's command line, ``python -m onboard.bundle`` (:mod:`.cli`).

Part of the onboard runtime: numpy-free, torch-free, stdlib + cryptography.
"""

from onboard.bundle.format import (
    FORMAT,
    KIND,
    MANIFEST,
    MODEL_METADATA_KEYS,
    SIGNATURE,
    BundleError,
    BundleInfo,
    PublicKeyLike,
    bundle_id,
    file_entry,
    key_id,
    load_public_key,
    manifest_bytes,
    parse_manifest,
    read_manifest,
    verify_bundle,
    verify_files,
    write_manifest,
)
from onboard.bundle.install import (
    FLEET_KEY_NAME,
    PUB_NAME,
    TRUCK_NAME,
    InstallResult,
    check_fleet_key,
    current_bundle,
    flashed_truck,
    install_bundle,
    rollback,
)

__all__ = [
    "FLEET_KEY_NAME", "FORMAT", "KIND", "MANIFEST", "MODEL_METADATA_KEYS", "PUB_NAME", "SIGNATURE", "TRUCK_NAME",
    "BundleError", "BundleInfo", "InstallResult", "PublicKeyLike", "bundle_id", "check_fleet_key",
    "current_bundle", "file_entry", "flashed_truck", "install_bundle", "key_id", "load_public_key",
    "manifest_bytes", "parse_manifest", "read_manifest", "rollback", "verify_bundle", "verify_files",
    "write_manifest",
]
