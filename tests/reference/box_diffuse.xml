<?xml version="1.0" encoding="utf-8"?>
<!-- Diffuse box: area light + point light, one-sided and two-sided diffuse.
     Reference: tests/reference/README.md. Render: scripts/make_references.py -->
<scene version="3.0.0">
    <default name="spp" value="64"/>
    <integrator type="path">
        <integer name="max_depth" value="6"/>
    </integrator>
    <sensor type="perspective">
        <float name="fov" value="38"/>
        <string name="fov_axis" value="x"/>
        <transform name="to_world">
            <lookat origin="0, 0, 3.4" target="0, 0, 0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="64"/>
            <integer name="height" value="64"/>
            <string name="pixel_format" value="rgb"/>
            <rfilter type="box"/>
        </film>
    </sensor>

    <bsdf type="diffuse" id="white">
        <rgb name="reflectance" value="0.75, 0.75, 0.72"/>
    </bsdf>
    <bsdf type="twosided" id="white2">
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.7, 0.72, 0.75"/>
        </bsdf>
    </bsdf>
    <bsdf type="diffuse" id="red">
        <rgb name="reflectance" value="0.65, 0.06, 0.05"/>
    </bsdf>
    <bsdf type="diffuse" id="green">
        <rgb name="reflectance" value="0.12, 0.45, 0.1"/>
    </bsdf>
    <bsdf type="diffuse" id="blue">
        <rgb name="reflectance" value="0.3, 0.4, 0.7"/>
    </bsdf>

    <!-- walls of [-1,1]^3, open toward the camera (+z); rectangles face the centre -->
    <shape type="rectangle" id="floor">
        <transform name="to_world"><lookat origin="0, -1, 0" target="0, 0, 0" up="0, 0, 1"/></transform>
        <ref id="white"/>
    </shape>
    <shape type="rectangle" id="ceiling">
        <transform name="to_world"><lookat origin="0, 1, 0" target="0, 0, 0" up="0, 0, 1"/></transform>
        <ref id="white"/>
    </shape>
    <shape type="rectangle" id="back">
        <transform name="to_world"><lookat origin="0, 0, -1" target="0, 0, 0" up="0, 1, 0"/></transform>
        <ref id="white2"/>
    </shape>
    <shape type="rectangle" id="left">
        <transform name="to_world"><lookat origin="-1, 0, 0" target="0, 0, 0" up="0, 1, 0"/></transform>
        <ref id="red"/>
    </shape>
    <shape type="rectangle" id="right">
        <transform name="to_world"><lookat origin="1, 0, 0" target="0, 0, 0" up="0, 1, 0"/></transform>
        <ref id="green"/>
    </shape>

    <shape type="rectangle" id="light">
        <transform name="to_world">
            <scale x="0.3" y="0.25"/>
            <lookat origin="0.1, 0.995, -0.1" target="0.1, 0, -0.1" up="0, 0, 1"/>
        </transform>
        <!-- no <bsdf>: Mitsuba gives an emitter a diffuse BSDF of reflectance 0 -->
        <emitter type="area">
            <rgb name="radiance" value="8, 7, 5"/>
        </emitter>
    </shape>

    <shape type="cube" id="box">
        <transform name="to_world">
            <scale value="0.3"/>
            <rotate y="1" angle="25"/>
            <translate x="0.35" y="-0.7" z="-0.25"/>
        </transform>
        <ref id="blue"/>
    </shape>

    <!-- one-sided panel facing away from the camera: its back is black -->
    <shape type="rectangle" id="panel">
        <transform name="to_world">
            <scale x="0.25" y="0.3"/>
            <lookat origin="-0.45, -0.35, 0.3" target="-0.45, -0.35, -1" up="0, 1, 0"/>
        </transform>
        <ref id="white"/>
    </shape>

    <emitter type="point">
        <point name="position" x="-0.5" y="0.6" z="0.4"/>
        <rgb name="intensity" value="0.6, 0.6, 0.8"/>
    </emitter>
</scene>
