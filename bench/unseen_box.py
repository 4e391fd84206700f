"""Write the held-out `box` scene of docs/roundtrip.md (not a built-in scene: an object no default was
chosen on) into a folder: a twisted rounded box (superellipsoid), grey `pplastic` alpha 0.06, under the
procedural sky rescaled to an HDR studio (radiance clipped at 10), rotated 40° about z.

    python bench/unseen_box.py OUT_DIR        # then: polsynth render OUT_DIR/box.xml -o ... --split
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the package, not bench/polsynth.py

XML = """<scene version="3.0.0">
    <shape type="ply" id="box">
        <string name="filename" value="meshes/box.ply"/>
        <bsdf type="pplastic">
            <rgb name="diffuse_reflectance" value="0.35, 0.35, 0.35"/>
            <float name="int_ior" value="1.5"/>
            <float name="ext_ior" value="1.0"/>
            <float name="alpha" value="0.06"/>
        </bsdf>
    </shape>
    <emitter type="envmap">
        <string name="filename" value="envmaps/studio.exr"/>
        <transform name="to_world"><rotate x="1" angle="90"/><rotate z="1" angle="40"/></transform>
    </emitter>
</scene>
"""


def box_mesh(exponent: float = 0.45, twist: float = 0.6):
    import trimesh

    ico = trimesh.creation.icosphere(subdivisions=6)
    d = np.asarray(ico.vertices)
    p = np.sign(d) * np.abs(d) ** exponent * np.array([0.45, 0.32, 0.5])
    a = twist * p[:, 2]
    c, s = np.cos(a), np.sin(a)
    v = np.stack([c * p[:, 0] - s * p[:, 1], s * p[:, 0] + c * p[:, 1], p[:, 2]], 1)
    return trimesh.Trimesh(v, np.asarray(ico.faces), process=False)


def main(out: Path) -> None:
    from polgs.exr import write_exr
    from polsynth.assets import procedural_sky

    (out / "meshes").mkdir(parents=True, exist_ok=True)
    (out / "envmaps").mkdir(parents=True, exist_ok=True)
    box_mesh().export(out / "meshes" / "box.ply")
    sky = procedural_sky()
    img = np.clip(sky * (30.0 / sky.max()), 0, 10).astype(np.float32)
    write_exr(out / "envmaps" / "studio.exr", {c: img[..., k] for k, c in enumerate("RGB")})
    (out / "box.xml").write_text(XML)
    print(f"wrote {out / 'box.xml'}")


if __name__ == "__main__":
    if len(sys.argv) != 2:
        raise SystemExit(__doc__)
    main(Path(sys.argv[1]))
