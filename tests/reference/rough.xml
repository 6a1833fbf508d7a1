<?xml version="1.0" encoding="utf-8"?>
<!-- Rough conductors (GGX gold sphere, Beckmann copper block, GGX mirror panel) on a
     diffuse floor under a constant environment, an area light and a point light.
     96x64 with fov_axis y. Reference: tests/reference/README.md -->
<scene version="3.0.0">
    <default name="spp" value="64"/>
    <integrator type="path">
        <integer name="max_depth" value="5"/>
    </integrator>
    <sensor type="perspective">
        <float name="fov" value="32"/>
        <string name="fov_axis" value="y"/>
        <transform name="to_world">
            <lookat origin="0.3, 1.4, 4.2" target="0, 0.35, 0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="96"/>
            <integer name="height" value="64"/>
            <string name="pixel_format" value="rgb"/>
            <rfilter type="box"/>
        </film>
    </sensor>

    <bsdf type="diffuse" id="floor_bsdf">
        <rgb name="reflectance" value="0.55, 0.55, 0.5"/>
    </bsdf>
    <bsdf type="roughconductor" id="rough_gold">
        <string name="distribution" value="ggx"/>
        <float name="alpha" value="0.25"/>
        <rgb name="eta" value="0.143, 0.374, 1.442"/>
        <rgb name="k" value="3.983, 2.385, 1.603"/>
    </bsdf>
    <bsdf type="roughconductor" id="rough_copper">
        <string name="distribution" value="beckmann"/>
        <float name="alpha" value="0.15"/>
        <rgb name="eta" value="0.2, 0.92, 1.1"/>
        <rgb name="k" value="3.9, 2.45, 2.14"/>
    </bsdf>
    <bsdf type="roughconductor" id="glossy_mirror">
        <string name="distribution" value="ggx"/>
        <float name="alpha" value="0.06"/>
        <string name="material" value="none"/>
        <rgb name="specular_reflectance" value="0.8, 0.85, 0.9"/>
    </bsdf>

    <shape type="rectangle" id="floor">
        <transform name="to_world">
            <scale value="3"/>
            <rotate x="1" angle="-90"/>
        </transform>
        <ref id="floor_bsdf"/>
    </shape>

    <shape type="ply" id="gold_ball">
        <string name="filename" value="meshes/sphere.ply"/>
        <transform name="to_world">
            <scale value="0.45"/>
            <translate x="-0.65" y="0.45" z="0.2"/>
        </transform>
        <ref id="rough_gold"/>
    </shape>

    <shape type="cube" id="copper_block">
        <transform name="to_world">
            <scale x="0.35" y="0.35" z="0.35"/>
            <rotate y="1" angle="35"/>
            <translate x="0.7" y="0.35" z="0.1"/>
        </transform>
        <ref id="rough_copper"/>
    </shape>

    <shape type="rectangle" id="panel">
        <transform name="to_world">
            <scale x="1.4" y="0.6"/>
            <lookat origin="0, 0.6, -0.9" target="0, 0.6, 1" up="0, 1, 0"/>
        </transform>
        <ref id="glossy_mirror"/>
    </shape>

    <shape type="rectangle" id="light">
        <transform name="to_world">
            <scale x="0.6" y="0.4"/>
            <lookat origin="-0.4, 2.4, 0.8" target="0, 0, 0" up="0, 1, 0"/>
        </transform>
        <ref id="floor_bsdf"/>
        <emitter type="area">
            <rgb name="radiance" value="4, 4, 3.6"/>
        </emitter>
    </shape>

    <emitter type="point">
        <point name="position" x="1.6" y="1.5" z="1.4"/>
        <rgb name="intensity" value="2.5, 2.2, 2"/>
    </emitter>
    <emitter type="constant">
        <rgb name="radiance" value="0.15, 0.18, 0.24"/>
    </emitter>
</scene>
