<?xml version="1.0" encoding="utf-8"?>
<!-- Specular box: perfect mirror, glass sphere (dielectric), smooth gold conductor,
     spot light + area light. Reference: tests/reference/README.md -->
<scene version="3.0.0">
    <default name="spp" value="64"/>
    <integrator type="path">
        <integer name="max_depth" value="6"/>
    </integrator>
    <sensor type="perspective">
        <float name="fov" value="40"/>
        <string name="fov_axis" value="x"/>
        <transform name="to_world">
            <lookat origin="0.2, 0.1, 3.3" target="0, -0.1, 0" up="0, 1, 0"/>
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
    <bsdf type="diffuse" id="orange">
        <rgb name="reflectance" value="0.7, 0.35, 0.1"/>
    </bsdf>
    <bsdf type="diffuse" id="teal">
        <rgb name="reflectance" value="0.1, 0.5, 0.5"/>
    </bsdf>
    <bsdf type="conductor" id="mirror">
        <string name="material" value="none"/>
    </bsdf>
    <bsdf type="conductor" id="gold">
        <rgb name="eta" value="0.143, 0.374, 1.442"/>
        <rgb name="k" value="3.983, 2.385, 1.603"/>
    </bsdf>
    <bsdf type="dielectric" id="glass">
        <float name="int_ior" value="1.5"/>
        <float name="ext_ior" value="1.0"/>
    </bsdf>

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
        <ref id="white"/>
    </shape>
    <shape type="rectangle" id="left">
        <transform name="to_world"><lookat origin="-1, 0, 0" target="0, 0, 0" up="0, 1, 0"/></transform>
        <ref id="orange"/>
    </shape>
    <shape type="rectangle" id="right">
        <transform name="to_world"><lookat origin="1, 0, 0" target="0, 0, 0" up="0, 1, 0"/></transform>
        <ref id="teal"/>
    </shape>

    <!-- a mirror on the left wall, tilted a little toward the camera -->
    <shape type="rectangle" id="mirror_panel">
        <transform name="to_world">
            <scale x="0.45" y="0.55"/>
            <lookat origin="-0.97, 0.05, -0.3" target="0, 0.05, 0.1" up="0, 1, 0"/>
        </transform>
        <ref id="mirror"/>
    </shape>

    <shape type="ply" id="glass_ball">
        <string name="filename" value="meshes/sphere.ply"/>
        <transform name="to_world">
            <scale value="0.33"/>
            <translate x="0.05" y="-0.67" z="0.15"/>
        </transform>
        <ref id="glass"/>
    </shape>

    <shape type="cube" id="gold_block">
        <transform name="to_world">
            <scale x="0.22" y="0.3" z="0.22"/>
            <rotate y="1" angle="-30"/>
            <translate x="0.55" y="-0.7" z="-0.45"/>
        </transform>
        <ref id="gold"/>
    </shape>

    <shape type="rectangle" id="light">
        <transform name="to_world">
            <scale x="0.35" y="0.3"/>
            <lookat origin="-0.1, 0.995, 0" target="-0.1, 0, 0" up="0, 0, 1"/>
        </transform>
        <ref id="white"/>
        <emitter type="area">
            <rgb name="radiance" value="5, 5, 4.5"/>
        </emitter>
    </shape>

    <emitter type="spot">
        <transform name="to_world">
            <lookat origin="0.6, 0.85, 0.7" target="0.0, -1, -0.4" up="0, 1, 0"/>
        </transform>
        <rgb name="intensity" value="5, 4.5, 4"/>
        <float name="cutoff_angle" value="28"/>
        <float name="beam_width" value="18"/>
    </emitter>
</scene>
