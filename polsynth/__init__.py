"""polsynth: ground-truth multi-view polarimetric datasets rendered with Mitsuba 3 (polarized variants).

polsynth depends on polgs (the dataset format, cameras, Stokes algebra), never the other way round.
Modules, in the order a render uses them:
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
