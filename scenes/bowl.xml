<!-- polsynth built-in scene: a glossy bowl whose inside is seen (concave: self-occlusion, interreflection).
     Mesh: meshes/bowl.ply, procedural (polsynth.assets.bowl_mesh): a half ellipsoid with a 0.05 wall and
     a round lip, one closed watertight surface with outward normals on both sides of the wall, open to
     +z, so the orbit rig's default elevation band (-10:60) looks into it from above the rim.
     Material: pplastic, a single mid albedo, eta 1.5, low roughness.
     Environment: open3d's "hall" skybox (MIT), shipped converted as envmaps/o3d_hall.exr (no open3d
     needed). The mesh is generated on first render. -->
<scene version="3.0.0">
    <bsdf type="pplastic" id="glaze">
        <rgb name="diffuse_reflectance" value="0.3, 0.4, 0.55"/>
        <float name="int_ior" value="1.5"/>
        <float name="ext_ior" value="1.0"/>
        <float name="alpha" value="0.03"/>
    </bsdf>
    <shape type="ply" id="bowl">
        <string name="filename" value="meshes/bowl.ply"/>
        <ref id="glaze"/>
    </shape>
    <emitter type="envmap">
        <string name="filename" value="envmaps/o3d_hall.exr"/>
        <transform name="to_world"><rotate x="1" angle="90"/></transform>
    </emitter>
</scene>
