<scene version="3.0.0">
    <!-- Relight a fit result (the folder written by `mi-svbrdf fit`) with a point light.

         Loads the result's object.ply and its EXR maps into the svbrdf BSDF. The maps live in
         the capture camera's image, so camera_to_world / camera_fov must be the capture camera
         of the scan (for the synthetic protocol and `mi-svbrdf scan-from-video` it is on +z at
         distance `distance`, looking at the origin). The view (sx, sy, sz) may differ from it:
         only surface points the capture camera saw have fitted maps.

         scene = mi.load_file("scenes/result_relight.xml", result="out/result", res=128,
                              lx=1, ly=1, lz=2)
         For an environment map or an area light under `path`: result_relight_env.xml.
    -->
    <default name="result" value="../out/result"/>
    <default name="res" value="256"/>
    <default name="spp" value="32"/>
    <default name="fov" value="60"/>
    <default name="distance" value="2"/>
    <!-- the view (default: the capture camera) -->
    <default name="sx" value="0"/>
    <default name="sy" value="0"/>
    <default name="sz" value="2"/>
    <!-- the point light -->
    <default name="lx" value="1.0"/>
    <default name="ly" value="1.0"/>
    <default name="lz" value="2.0"/>
    <default name="intensity" value="4.0"/>
    <!-- direct (one bounce, as in the fit) or path -->
    <default name="integrator" value="direct"/>

    <integrator type="$integrator"/>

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

    <emitter type="point" id="light">
        <point name="position" x="$lx" y="$ly" z="$lz"/>
        <rgb name="intensity" value="$intensity"/>
    </emitter>
</scene>
