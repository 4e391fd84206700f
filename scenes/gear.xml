<!-- polsynth built-in scene: a spur gear standing on edge, with the detail a smooth blob lacks: sharp
     creases (12 trapezoidal teeth, the rims of both faces), a thin protrusion (an axle of radius 0.035,
     3.5 % of the gear's width, out of its -y face) and a cavity (a blind hole, 0.4 across and 0.16 deep,
     in its +y face; the orbit rig looks into it from the +y side).
     Mesh: meshes/gear.ply, procedural (polsynth.assets.gear_mesh): one watertight surface with outward
     normals, split vertices at every crease so the shading normals stay sharp; generated on first render.
     Material: pplastic, a green coloured plastic, eta 1.5, moderate roughness.
     Environment: open3d's "park" skybox (MIT), shipped converted as envmaps/o3d_park.exr. -->
<scene version="3.0.0">
    <bsdf type="pplastic" id="gear_mat">
        <rgb name="diffuse_reflectance" value="0.15, 0.45, 0.2"/>
        <float name="int_ior" value="1.5"/>
        <float name="ext_ior" value="1.0"/>
        <float name="alpha" value="0.12"/>
    </bsdf>
    <shape type="ply" id="gear">
        <string name="filename" value="meshes/gear.ply"/>
        <ref id="gear_mat"/>
    </shape>
    <emitter type="envmap">
        <string name="filename" value="envmaps/o3d_park.exr"/>
        <transform name="to_world"><rotate x="1" angle="90"/></transform>
    </emitter>
</scene>
