<!-- polsynth built-in scene: a mixed object, a dielectric body inside a metal ring (two shapes, two
     kinds of polarization: the body's Fresnel reflection polarizes s-wise, the gold ring's complex
     Fresnel also phase-shifts, and its light is all specular under - -split).
     Meshes: meshes/mixed_body.ply (egg-like surface of revolution with a waist) and meshes/mixed_ring.ply
     (a torus around the waist, 0.055 clear of the body), procedural (polsynth.assets.mixed_body_mesh,
     mixed_ring_mesh), generated on first render. The GT mesh.ply holds both.
     Materials: body pplastic, warm mid albedo, eta 1.5, low roughness; ring roughconductor, gold (Au),
     alpha 0.05.
     Environment: open3d's "park" skybox (MIT), shipped converted as envmaps/o3d_park.exr. -->
<scene version="3.0.0">
    <bsdf type="pplastic" id="body_mat">
        <rgb name="diffuse_reflectance" value="0.6, 0.25, 0.2"/>
        <float name="int_ior" value="1.5"/>
        <float name="ext_ior" value="1.0"/>
        <float name="alpha" value="0.04"/>
    </bsdf>
    <bsdf type="roughconductor" id="ring_mat">
        <string name="material" value="Au"/>
        <float name="alpha" value="0.05"/>
    </bsdf>
    <shape type="ply" id="body">
        <string name="filename" value="meshes/mixed_body.ply"/>
        <ref id="body_mat"/>
    </shape>
    <shape type="ply" id="ring">
        <string name="filename" value="meshes/mixed_ring.ply"/>
        <ref id="ring_mat"/>
    </shape>
    <emitter type="envmap">
        <string name="filename" value="envmaps/o3d_park.exr"/>
        <transform name="to_world"><rotate x="1" angle="90"/></transform>
    </emitter>
</scene>
