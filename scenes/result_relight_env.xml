<scene version="3.0.0">
    <!-- Relight a fit result under the `path` integrator with an environment map and an area
         light (a rectangle above the object, facing it). Set either one's scale/radiance to 0 to
         use only the other. The result's maps, mesh and capture camera are loaded as in
         result_relight.xml.

         scene = mi.load_file("scenes/result_relight_env.xml", result="out/result", res=128)
    -->
    <default name="result" value="../out/result"/>
    <default name="res" value="256"/>
    <default name="spp" value="64"/>
    <default name="max_depth" value="4"/>
    <default name="fov" value="60"/>
    <default name="distance" value="2"/>
    <default name="sx" value="0"/>
    <default name="sy" value="0"/>
    <default name="sz" value="2"/>
    <!-- the environment map (latitude-longitude EXR) and its scale -->
    <default name="envmap" value="textures/sky.exr"/>
    <default name="env_scale" value="1.0"/>
    <!-- the area light: a square of side 2 * area_size at height area_y, tilted to the object -->
    <default name="area_radiance" value="3.0"/>
    <default name="area_size" value="0.4"/>
    <default name="area_y" value="2.0"/>

    <integrator type="path">
        <integer name="max_depth" value="$max_depth"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="$fov"/>
        <string name="fov_axis" value="x"/>
        <transform name="to_world"><lookat origin="$sx, $sy, $sz" target="0, 0, 0" up="0, 1, 0"/></transform>
        <film type="hdrfilm">
            <integer name="width" value="$res"/>
            <integer name="height" value="$res"/>
            <rfilter type="box"/>
        </film>
        <sampler type="independent"><integer name="sample_count" value="$spp"/></sampler>
    </sensor>

    <shape type="ply" id="object">
        <string name="filename" value="$result/object.ply"/>
        <boolean name="face_normals" value="true"/>
        <bsdf type="svbrdf" id="material">
            <string name="diffuse" value="$result/diffuse.exr"/>
            <string name="specular" value="$result/specular.exr"/>
            <string name="roughness" value="$result/roughness.exr"/>
            <string name="detail_normal" value="$result/detail_normal.exr"/>
            <string name="base_normal" value="$result/base_normal.exr"/>
            <transform name="camera_to_world"><lookat origin="0, 0, $distance" target="0, 0, 0" up="0, 1, 0"/></transform>
            <float name="camera_fov" value="$fov"/>
        </bsdf>
    </shape>

    <emitter type="envmap" id="environment">
        <string name="filename" value="$envmap"/>
        <float name="scale" value="$env_scale"/>
    </emitter>

    <shape type="rectangle" id="area_light">
        <transform name="to_world">
            <scale value="$area_size"/>
            <lookat origin="0.8, $area_y, 1.2" target="0, 0, 0" up="0, 1, 0"/>
        </transform>
        <emitter type="area">
            <rgb name="radiance" value="$area_radiance"/>
        </emitter>
    </shape>
</scene>
