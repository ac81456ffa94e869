"""Optional dependencies of the fleet link: whether they are installed, and what to say when not.

The core install (``pip install fgwp-mav``: ``solve``, the fleet link, the daemon on pymavlink)
works without them. MAVSDK is the ``mavsdk`` extra because mavsdk 4.x ships wheels only for
manylinux_2_28 x86_64/aarch64, Windows and macOS 15 arm64, and no sdist: requiring it would make
``pip install fgwp-mav`` fail on 32-bit Raspberry Pi OS or an older macOS.
"""

from __future__ import annotations

MAVSDK_MISSING = (
    "the MAVSDK backend needs the mavsdk package (4.x), which cannot be imported here: "
    "pip install 'fgwp-mav[mavsdk]' (mavsdk 4.x has wheels for manylinux_2_28 x86_64/aarch64, "
    "Windows and macOS 15 arm64 only)"
)


def mavsdk_installed() -> bool:
    """True when ``mavsdk.asyncio`` (mavsdk 4.x, the native binding) can be imported here."""
    try:
        # imported only to learn whether it can be (F401, unused, is the point here)
        import mavsdk.asyncio  # noqa: F401
    except ImportError:
        return False
    return True
