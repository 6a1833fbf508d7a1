<?xml version="1.0" encoding="utf-8"?>
<!-- Rough conductors lit only by an area light and a point light (issue 17), so that
     every integrator, the bidirectional ones included, can render it: a GGX gold
     sphere, a Beckmann copper cube and a GGX glossy panel (material none) in front of
     diffuse floor and walls; no environment. 64x48. Reference: tests/reference/README.md -->
<scene version="3.0.0">
    <default name="spp" value="64"/>
    <integrator type="path">
        <integer name="max_depth" value="6"/>
    </integrator>
    <sensor type="perspective">
        <float name="fov" value="42"/>
        <string name="fov_axis" value="x"/>
        <transform name="to_world">
            <lookat origin="0.2, 1.1, 3.4" target="0, 0.45, 0" up="0, 1, 0"/>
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

    <bsdf type="diffuse" id="floor_bsdf">
        <rgb name="reflectance" value="0.55, 0.55, 0.5"/>
    </bsdf>
    <bsdf type="diffuse" id="wall_bsdf">
        <rgb name="reflectance" value="0.6, 0.6, 0.6"/>
    </bsdf>
    <bsdf type="diffuse" id="red">
        <rgb name="reflectance" value="0.6, 0.08, 0.06"/>
    </bsdf>
    <bsdf type="diffuse" id="black">
        <rgb name="reflectance" value="0"/>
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

    <!-- one-sided floor (y = 0), back wall (z = -1.3) and red left wall (x = -1.6) -->
    <shape type="rectangle" id="floor">
        <transform name="to_world">
            <scale value="3"/>
            <rotate x="1" angle="-90"/>
        </transform>
        <ref id="floor_bsdf"/>
    </shape>
    <shape type="rectangle" id="back">
        <transform name="to_world">
            <scale x="3" y="1.5"/>
            <lookat origin="0, 1.5, -1.3" target="0, 1.5, 0" up="0, 1, 0"/>
        </transform>
        <ref id="wall_bsdf"/>
    </shape>
    <shape type="rectangle" id="left">
        <transform name="to_world">
            <scale x="3" y="1.5"/>
            <lookat origin="-1.6, 1.5, 0" target="0, 1.5, 0" up="0, 1, 0"/>
        </transform>
        <ref id="red"/>
    </shape>

    <shape type="ply" id="gold_ball">
        <string name="filename" value="meshes/sphere.ply"/>
        <transform name="to_world">
            <scale value="0.42"/>
            <translate x="-0.6" y="0.42" z="0.15"/>
        </transform>
        <ref id="rough_gold"/>
    </shape>

    <shape type="cube" id="copper_block">
        <transform name="to_world">
            <scale value="0.32"/>
            <rotate y="1" angle="35"/>
            <translate x="0.65" y="0.32" z="0.05"/>
        </transform>
        <ref id="rough_copper"/>
    </shape>

    <shape type="rectangle" id="panel">
        <transform name="to_world">
            <scale x="1.3" y="0.55"/>
            <lookat origin="0.1, 0.7, -1.0" target="0.1, 0.7, 1" up="0, 1, 0"/>
        </transform>
        <ref id="glossy_mirror"/>
    </shape>

    <!-- The lamp reflects nothing (explicit zero-reflectance BSDF, as in glass_mirror). -->
    <shape type="rectangle" id="light">
        <transform name="to_world">
            <scale x="0.5" y="0.35"/>
            <lookat origin="-0.3, 2.3, 0.7" target="0, 0, 0" up="0, 1, 0"/>
        </transform>
        <ref id="black"/>
        <emitter type="area">
            <rgb name="radiance" value="6, 6, 5.4"/>
        </emitter>
    </shape>

    <emitter type="point">
        <point name="position" x="1.4" y="1.6" z="1.5"/>
        <rgb name="intensity" value="1.5, 1.35, 1.2"/>
    </emitter>
</scene>
