"""A low-poly Panda for fast software rendering, generated from the installed ManiSkill's own files.

The stock visual meshes dominate render time on a CPU (the wrist camera's D415 mesh alone has
425k triangles). The generated URDF keeps every joint, inertia and collision shape and only
replaces each visual mesh by the link's collision mesh (the D415 by its collision box), so the
physics is unchanged and what the cameras see is the same arm, coarser.
"""

from __future__ import annotations

import functools
import hashlib
import os
import shutil
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path


@functools.lru_cache(maxsize=1)
def lowpoly_panda_wristcam():
    """ManiSkill's ``PandaWristCam`` agent drawn with the low-poly description: a subclass, not
    registered, so only the envs that ask for it (``vihe.sim.maniskill.make_env``) use it.
    ``planning_urdf_path`` keeps the stock file for the motion planner."""
    from mani_skill.agents.robots.panda.panda_wristcam import PandaWristCam

    stock = str(PandaWristCam.urdf_path)
    attributes = {"urdf_path": str(lowpoly_panda_urdf(stock)), "planning_urdf_path": stock}
    return type("LowPolyPandaWristCam", (PandaWristCam,), attributes)


def _cache_dir() -> Path:
    return Path(os.environ.get("VIHE_CACHE_DIR") or Path.home() / ".cache" / "vihe") / "assets"


def lowpoly_panda_urdf(source: str | Path | None = None) -> Path:
    """Path of the low-poly ``panda_v3`` URDF (and its SRDF beside it), generated once."""
    if source is None:
        from mani_skill.agents.robots.panda.panda_wristcam import PandaWristCam

        source = PandaWristCam.urdf_path
    source = Path(source)
    # A digest of the source path: str hashes change from process to process.
    digest = hashlib.sha1(str(source.resolve()).encode()).hexdigest()[:10]
    folder = _cache_dir() / f"{source.stem}_lowpoly_{digest}"
    target = folder / f"{source.stem}_lowpoly.urdf"
    if target.is_file() and target.with_suffix(".srdf").is_file():
        return target
    root = ET.parse(source).getroot()
    base = source.parent
    for link in root.iter("link"):
        collisions = link.findall("collision")
        for visual in link.findall("visual"):
            mesh = visual.find("geometry/mesh")
            if mesh is None:
                continue
            name = mesh.get("filename", "")
            if "/visual/" in name:
                low = name.replace("/visual/", "/collision/").rsplit(".", 1)[0] + ".stl"
                if (base / low).is_file():
                    mesh.set("filename", low)
                    continue
            box = next((c for c in collisions if c.find("geometry/box") is not None), None)
            if box is not None:  # e.g. the camera housing: draw its collision box
                link.remove(visual)
                new = ET.SubElement(link, "visual")
                for child in box:
                    new.append(child)
    folder.mkdir(parents=True, exist_ok=True)
    # Mesh paths stay relative: SAPIEN and mplib both resolve them from the URDF's folder, where
    # links to the package's asset folders stand in for the originals.
    for mesh in root.iter("mesh"):
        top = mesh.get("filename", "").split("/")[0]
        link_path = folder / top
        if top and (base / top).is_dir() and not link_path.exists():
            link_path.symlink_to((base / top).resolve(), target_is_directory=True)
    fd, tmp = tempfile.mkstemp(dir=folder, suffix=".urdf.tmp")
    os.close(fd)
    ET.ElementTree(root).write(tmp)
    shutil.copyfile(source.with_suffix(".srdf"), target.with_suffix(".srdf"))
    os.replace(tmp, target)
    return target
