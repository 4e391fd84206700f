<!-- polsynth built-in scene: a vase with spatially varying albedo.
     Mesh: meshes/vase.ply (surface of revolution with uv), procedural (polsynth.assets.vase_mesh).
     Texture: textures/albedo_checker.png, procedural (polsynth.assets.albedo_texture), sRGB.
     Material: pplastic with the bitmap as diffuse_reflectance, eta 1.5, low roughness.
     Environment: open3d's "hall" skybox (open3d/resources/hall_skybox.ktx, MIT), converted once to the
     shipped envmaps/o3d_hall.exr (no open3d needed). Mesh and texture are generated on first render. -->
<scene version="3.0.0">
    <shape type="ply" id="vase">
        <string name="filename" value="meshes/vase.ply"/>
        <bsdf type="pplastic">
            <texture type="bitmap" name="diffuse_reflectance">
                <string name="filename" value="textures/albedo_checker.png"/>
            </texture>
            <float name="int_ior" value="1.5"/>
            <float name="ext_ior" value="1.0"/>
            <float name="alpha" value="0.08"/>
        </bsdf>
    </shape>
    <emitter type="envmap">
        <string name="filename" value="envmaps/o3d_hall.exr"/>
        <transform name="to_world"><rotate x="1" angle="90"/></transform>
    </emitter>
</scene>
