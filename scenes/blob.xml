<!-- polsynth built-in scene: a smooth, texture-less, statue-like blob.
     Mesh: meshes/blob.ply, procedural (polsynth.assets.blob_mesh), generated on first render.
     Material: pplastic (Baek et al. 2018 pBRDF), eta 1.5, low roughness.
     Environment: open3d's "park" skybox (open3d/resources/park_skybox.ktx, MIT), converted once to the
     lat-long envmaps/o3d_park.exr shipped with the scenes (polsynth.assets; no open3d needed);
     rotated so the sky is world +z. No sensors: polsynth renders an orbit rig. -->
<scene version="3.0.0">
    <bsdf type="pplastic" id="mat">
        <rgb name="diffuse_reflectance" value="0.55, 0.5, 0.45"/>
        <float name="int_ior" value="1.5"/>
        <float name="ext_ior" value="1.0"/>
        <float name="alpha" value="0.05"/>
    </bsdf>
    <shape type="ply" id="blob">
        <string name="filename" value="meshes/blob.ply"/>
        <ref id="mat"/>
    </shape>
    <emitter type="envmap">
        <string name="filename" value="envmaps/o3d_park.exr"/>
        <transform name="to_world"><rotate x="1" angle="90"/></transform>
    </emitter>
</scene>
