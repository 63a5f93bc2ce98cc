"""Make SAPIEN find a Vulkan device on a machine without one, with no user action.

``scripts/fetch_vulkan.sh`` extracts Mesa's lavapipe (a CPU Vulkan driver, from Debian's
bookworm-backports: Debian 12's own Mesa 22 is too old for SAPIEN 3) and the Vulkan loader into
``<venv>/vulkan/``. :func:`ensure_vulkan` points the loader at that driver and loads its two
newer libraries by absolute path before SAPIEN starts, so neither ``VK_ICD_FILENAMES`` nor
``LD_LIBRARY_PATH`` has to be exported by hand. A machine with its own Vulkan driver (a GPU) is
left alone: its driver wins.
"""

from __future__ import annotations

import ctypes
import os
import sys
from pathlib import Path

SYSTEM_ICD_DIRS = ("/usr/share/vulkan/icd.d", "/etc/vulkan/icd.d", "/usr/local/share/vulkan/icd.d")
_done = False


def software_vulkan_dir() -> Path:
    return Path(os.environ.get("VIHE_VULKAN_DIR") or Path(sys.prefix) / "vulkan")


def system_has_vulkan_driver() -> bool:
    for folder in SYSTEM_ICD_DIRS:
        if Path(folder).is_dir() and any(Path(folder).glob("*.json")):
            return True
    return False


def ensure_vulkan() -> str:
    """Configure Vulkan for SAPIEN; call before importing sapien / mani_skill.

    Returns ``"system"`` (a driver is installed or the user set ``VK_ICD_FILENAMES``),
    ``"lavapipe"`` (the project's software driver) or ``"none"`` (neither: SAPIEN will fail to
    render, and the error says to run ``scripts/fetch_vulkan.sh``).
    """
    global _done
    if os.environ.get("VK_ICD_FILENAMES") or system_has_vulkan_driver():
        return "system"
    root = software_vulkan_dir()
    icd = root / "lvp_icd.json"
    if not icd.is_file():
        return "none"
    if not _done:
        libdir = root / "usr" / "lib" / "x86_64-linux-gnu"
        # Loaded by absolute path with RTLD_GLOBAL: later dlopen()s by soname reuse them.
        for name in ("libdrm.so.2", "libdrm_amdgpu.so.1", "libvulkan.so.1"):
            if (libdir / name).exists():
                ctypes.CDLL(str(libdir / name), mode=ctypes.RTLD_GLOBAL)
        os.environ["VK_ICD_FILENAMES"] = str(icd)
        _done = True
    return "lavapipe"
