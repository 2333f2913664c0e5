<scene version="3.0.0">
    <!-- The bundled default scan scene: the shipped Stanford bunny with an svbrdf material
         (tiles+paint, 128² maps in textures/, made by make_textures.py), seen by the capture
         camera of the synthetic protocol (distance 2, horizontal fov 60°) and lit by one point
         light (the flashlight). The maps live in the capture camera's image: the BSDF projects
         each surface point into that camera (camera_to_world, camera_fov) to look them up.

         mi.set_variant("llvm_ad_rgb"); mi_svbrdf.register()
         scene = mi.load_file("scenes/default_scan.xml", res=128, lx=0.5, ly=0.5, lz=2)
         img = mi.render(scene)
    -->
    <default name="res" value="256"/>
    <default name="spp" value="16"/>
    <default name="mesh" value="meshes/bunny.ply"/>
    <default name="maps" value="textures"/>
    <!-- the flashlight: position and intensity -->
    <default name="lx" value="0.5"/>
    <default name="ly" value="0.5"/>
    <default name="lz" value="2.0"/>
    <default name="intensity" value="6.0"/>

    <integrator type="direct"/>

    <sensor type="perspective">
        <float name="fov" value="60"/>
        <string name="fov_axis" value="x"/>
        <transform name="to_world"><lookat origin="0, 0, 2" target="0, 0, 0" up="0, 1, 0"/></transform>
        <film type="hdrfilm">
            <integer name="width" value="$res"/>
            <integer name="height" value="$res"/>
            <rfilter type="box"/>
        </film>
        <sampler type="independent"><integer name="sample_count" value="$spp"/></sampler>
    </sensor>

    <shape type="ply" id="object">
        <string name="filename" value="$mesh"/>
        <bsdf type="svbrdf" id="material">
            <string name="diffuse" value="$maps/diffuse.exr"/>
            <string name="specular" value="$maps/specular.exr"/>
            <string name="roughness" value="$maps/roughness.exr"/>
            <string name="detail_normal" value="$maps/detail_normal.exr"/>
            <transform name="camera_to_world"><lookat origin="0, 0, 2" target="0, 0, 0" up="0, 1, 0"/></transform>
            <float name="camera_fov" value="60"/>
        </bsdf>
    </shape>

    <emitter type="point" id="flashlight">
        <point name="position" x="$lx" y="$ly" z="$lz"/>
        <rgb name="intensity" value="$intensity"/>
    </emitter>
</scene>
