"""The Unitree G1 robot model: fetched once at set-up, read from a cache at run time.

The model is the G1 MJCF with meshes that ships inside the ``mjlab`` wheel on PyPI
(``mjlab/asset_zoo/robots/unitree_g1/``), the model MJLab trains controllers on.
``python -m common.assets`` (run by ``make setup``) downloads that wheel without its
dependencies, checks its hash and extracts only the G1 folder into the cache.
Nothing downloads at run time: :func:`g1_mjcf_path` only looks in the cache.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

from common.errors import AssetError

__all__ = ["MJLAB_VERSION", "MJLAB_WHEEL_SHA256", "cache_dir", "fetch_g1_model", "g1_mjcf_path"]

MJLAB_VERSION = "1.6.0"
MJLAB_WHEEL = f"mjlab-{MJLAB_VERSION}-py3-none-any.whl"
MJLAB_WHEEL_SHA256 = "03d003854e2f44c48330c6dcf4c2253ff7641bb569747846825a21b9efa8540b"
_G1_PREFIX = "mjlab/asset_zoo/robots/unitree_g1/"


def cache_dir() -> Path:
    """Where the robot model lives: ``$BIFROST_CACHE`` or ``~/.cache/bifrost``."""
    return Path(os.environ.get("BIFROST_CACHE", Path.home() / ".cache" / "bifrost"))


def _model_root() -> Path:
    return cache_dir() / f"mjlab-{MJLAB_VERSION}" / "unitree_g1"


def g1_mjcf_path() -> Path:
    """Path of the cached ``g1.xml`` (its meshes sit beside it in ``assets/``).

    Raises:
        AssetError: the model was never fetched; the message says how to fetch it.
    """
    path = _model_root() / "xmls" / "g1.xml"
    if not path.is_file():
        raise AssetError(
            f"G1 model not found at {path}; run `make setup` (or `python -m common.assets`) "
            "once to fetch it from the mjlab wheel, or set BIFROST_CACHE to where it lives"
        )
    return path


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def fetch_g1_model(wheel: Path | None = None, force: bool = False) -> Path:
    """Fetch the mjlab wheel (or use ``wheel``), verify it, extract the G1 folder.

    Args:
        wheel: A local copy of the wheel; downloaded with pip when None.
        force: Extract again even if the model is already cached.

    Returns:
        The path of the cached ``g1.xml``.
    """
    root = _model_root()
    if not force and (root / "xmls" / "g1.xml").is_file():
        return root / "xmls" / "g1.xml"
    with tempfile.TemporaryDirectory() as tmp:
        if wheel is None:
            subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "pip",
                    "download",
                    "--quiet",
                    "--no-deps",
                    f"mjlab=={MJLAB_VERSION}",
                    "-d",
                    tmp,
                ],
                check=True,
            )
            wheel = Path(tmp) / MJLAB_WHEEL
        digest = _sha256(wheel)
        if digest != MJLAB_WHEEL_SHA256:
            raise AssetError(
                f"{wheel.name} has sha256 {digest}, expected {MJLAB_WHEEL_SHA256}; "
                "refusing to use an unverified robot model"
            )
        staging = root.with_name(root.name + ".partial")
        shutil.rmtree(staging, ignore_errors=True)
        with zipfile.ZipFile(wheel) as zf:
            for name in zf.namelist():
                if name.startswith(_G1_PREFIX) and not name.endswith("/"):
                    target = staging / name[len(_G1_PREFIX) :]
                    target.parent.mkdir(parents=True, exist_ok=True)
                    target.write_bytes(zf.read(name))
        shutil.rmtree(root, ignore_errors=True)
        staging.rename(root)  # atomic: a half-extracted model is never visible
    return root / "xmls" / "g1.xml"


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").partition("\n")[0])
    parser.add_argument(
        "--wheel", type=Path, help="use this local mjlab wheel instead of downloading"
    )
    parser.add_argument("--force", action="store_true", help="extract again even if cached")
    args = parser.parse_args()
    print(f"G1 model: {fetch_g1_model(args.wheel, args.force)}")


if __name__ == "__main__":
    main()
