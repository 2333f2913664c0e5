<scene version="3.0.0">
    <!-- A material preview: svbrdf maps on a sphere and on a tilted plane, looked up by the
         shapes' uv coordinates (no capture camera), under a point light and an environment map.
         `maps` names a folder with diffuse.exr, specular.exr, roughness.exr and
         detail_normal.exr (default: the bundled procedural material in textures/).

         scene = mi.load_file("scenes/material_preview.xml", res=128, maps="textures")
    -->
    <default name="maps" value="textures"/>
    <default name="res" value="256"/>
    <default name="spp" value="32"/>
    <default name="max_depth" value="3"/>
    <default name="lx" value="1.5"/>
    <default name="ly" value="2.0"/>
    <default name="lz" value="3.0"/>
    <default name="intensity" value="12.0"/>
    <default name="envmap" value="textures/sky.exr"/>
    <default name="env_scale" value="0.5"/>

    <integrator type="path">
        <integer name="max_depth" value="$max_depth"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="40"/>
        <string name="fov_axis" value="x"/>
        <transform name="to_world"><lookat origin="0, 0.6, 3.6" target="0, 0, 0" up="0, 1, 0"/></transform>
        <film type="hdrfilm">
            <integer name="width" value="$res"/>
            <integer name="height" value="$res"/>
            <rfilter type="box"/>
        </film>
        <sampler type="independent"><integer name="sample_count" value="$spp"/></sampler>
    </sensor>

    <bsdf type="svbrdf" id="material">
        <string name="diffuse" value="$maps/diffuse.exr"/>
        <string name="specular" value="$maps/specular.exr"/>
        <string name="roughness" value="$maps/roughness.exr"/>
        <string name="detail_normal" value="$maps/detail_normal.exr"/>
    </bsdf>

    <shape type="sphere" id="sphere">
        <point name="center" x="-0.6" y="0" z="0"/>
        <float name="radius" value="0.5"/>
        <ref id="material"/>
    </shape>

    <shape type="rectangle" id="plane">
        <transform name="to_world">
            <scale value="0.5"/>
            <rotate x="1" angle="-25"/>
            <translate x="0.6" y="0" z="0"/>
        </transform>
        <ref id="material"/>
    </shape>

    <emitter type="point" id="light">
        <point name="position" x="$lx" y="$ly" z="$lz"/>
        <rgb name="intensity" value="$intensity"/>
    </emitter>

    <emitter type="envmap" id="environment">
        <string name="filename" value="$envmap"/>
        <float name="scale" value="$env_scale"/>
    </emitter>
</scene>
