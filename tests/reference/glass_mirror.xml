<?xml version="1.0" encoding="utf-8"?>
<!-- Glass and mirror in a closed diffuse box lit only by a small area light (issue 16):
     the camera sees the walls through a smooth glass sphere, the light makes a caustic
     under it, a rotated mirror cube reflects both. Reference: tests/reference/README.md -->
<scene version="3.0.0">
    <default name="spp" value="64"/>
    <integrator type="path">
        <integer name="max_depth" value="8"/>
    </integrator>
    <sensor type="perspective">
        <float name="fov" value="55"/>
        <string name="fov_axis" value="x"/>
        <transform name="to_world">
            <lookat origin="0, 0.05, 1.9" target="0, -0.5, 0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="64"/>
            <integer name="height" value="48"/>
            <string name="pixel_format" value="rgb"/>
            <rfilter type="box"/>
        </film>
    </sensor>

    <bsdf type="diffuse" id="white">
        <rgb name="reflectance" value="0.75, 0.75, 0.72"/>
    </bsdf>
    <bsdf type="diffuse" id="red">
        <rgb name="reflectance" value="0.65, 0.06, 0.05"/>
    </bsdf>
    <bsdf type="diffuse" id="green">
        <rgb name="reflectance" value="0.12, 0.45, 0.1"/>
    </bsdf>
    <bsdf type="diffuse" id="black">
        <rgb name="reflectance" value="0"/>
    </bsdf>
    <bsdf type="conductor" id="mirror">
        <string name="material" value="none"/>
    </bsdf>
    <bsdf type="dielectric" id="glass">
        <float name="int_ior" value="1.5"/>
        <float name="ext_ior" value="1.0"/>
    </bsdf>

    <!-- closed box x, y in [-1, 1], z in [-1, 2]; every wall faces inward -->
    <shape type="rectangle" id="floor">
        <transform name="to_world">
            <scale y="1.5"/>
            <lookat origin="0, -1, 0.5" target="0, 0, 0.5" up="0, 0, 1"/>
        </transform>
        <ref id="white"/>
    </shape>
    <shape type="rectangle" id="ceiling">
        <transform name="to_world">
            <scale y="1.5"/>
            <lookat origin="0, 1, 0.5" target="0, 0, 0.5" up="0, 0, 1"/>
        </transform>
        <ref id="white"/>
    </shape>
    <shape type="rectangle" id="back">
        <transform name="to_world"><lookat origin="0, 0, -1" target="0, 0, 0" up="0, 1, 0"/></transform>
        <ref id="white"/>
    </shape>
    <shape type="rectangle" id="front">
        <transform name="to_world"><lookat origin="0, 0, 2" target="0, 0, 0" up="0, 1, 0"/></transform>
        <ref id="white"/>
    </shape>
    <shape type="rectangle" id="left">
        <transform name="to_world">
            <scale x="1.5"/>
            <lookat origin="-1, 0, 0.5" target="0, 0, 0.5" up="0, 1, 0"/>
        </transform>
        <ref id="red"/>
    </shape>
    <shape type="rectangle" id="right">
        <transform name="to_world">
            <scale x="1.5"/>
            <lookat origin="1, 0, 0.5" target="0, 0, 0.5" up="0, 1, 0"/>
        </transform>
        <ref id="green"/>
    </shape>

    <shape type="cube" id="mirror_cube">
        <transform name="to_world">
            <scale value="0.28"/>
            <rotate y="1" angle="35"/>
            <rotate x="1" angle="10"/>
            <translate x="-0.5" y="-0.68" z="-0.45"/>
        </transform>
        <ref id="mirror"/>
    </shape>

    <shape type="ply" id="glass_ball">
        <string name="filename" value="meshes/sphere.ply"/>
        <transform name="to_world">
            <scale value="0.38"/>
            <translate x="0.3" y="-0.62" z="0.15"/>
        </transform>
        <ref id="glass"/>
    </shape>

    <!-- The lamp reflects nothing. Mitsuba gives a bsdf-less emitter shape reflectance 0
         too, but that form is issue 19's; here it is explicit so both renderers agree. -->
    <shape type="rectangle" id="light">
        <transform name="to_world">
            <scale x="0.25" y="0.2"/>
            <lookat origin="0.05, 0.995, -0.45" target="0.05, 0, -0.45" up="0, 0, 1"/>
        </transform>
        <ref id="black"/>
        <emitter type="area">
            <rgb name="radiance" value="12, 11, 9.5"/>
        </emitter>
    </shape>
</scene>
