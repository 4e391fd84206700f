"""polsynth: ground-truth multi-view polarimetric datasets rendered with Mitsuba 3 (polarized variants).

From Python: `polsynth.render_dataset(scene_xml, out, polsynth.RenderSettings(...))` renders a dataset
(polsynth/pipeline.py; `polsynth render` is a thin layer over it); everything it refuses is a RenderError.

polsynth depends on polgs (the dataset format, cameras, Stokes algebra), never the other way round.
Modules, in the order a render uses them:
  pipeline - render_dataset: settings checked, cameras planned, views rendered, the dataset finalized
  assets  - procedural meshes, textures and environment maps the built-in scenes reference
  envmap  - KTX cubemap decoding, cube/lat-long conversion, the dataset's GT environment map
  scene   - loading a scene XML (clear errors), its shapes, materials, emitter and GT mesh
  rig     - cameras: OpenCV Camera <-> Mitsuba perspective sensor, the orbit rig
  render  - one view: Stokes (+ diffuse/specular split) and pixel-centre GT geometry
  sensor  - the polarization-camera model (I0/I45/I90/I135, noise, quantization, mosaic)
  preview - PNG previews of s0, AoP and DoP
  suite   - benchmark suites: TOML -> entries (manifest.json) -> (dataset, view range) work units
  cli     - `polsynth render`, `polsynth suite`
"""

__version__ = "0.1.0"

# what `polsynth.NAME` gives, from polsynth/pipeline.py (imported on first use: `import polsynth` stays cheap)
_LIBRARY = ("render_dataset", "RenderSettings", "RenderResult", "SettingsError")


class RenderError(RuntimeError):
    """A render that cannot be done: a bad setting (SettingsError), a scene that cannot be used
    (polsynth.scene.SceneError), an output folder that cannot be used; the message is one line naming it."""


def __getattr__(name: str):
    if name in _LIBRARY:
        from . import pipeline

        return getattr(pipeline, name)
    raise AttributeError(f"module 'polsynth' has no attribute {name!r}")
