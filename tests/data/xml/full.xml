<?xml version="1.0" encoding="utf-8"?>
<!-- Every element the importer supports; tests/test_mitsuba_xml.py checks the numbers. -->
<scene version="3.0.0">
    <default name="spp" value="16"/>
    <default name="red" value="0.6"/>

    <integrator type="path">
        <integer name="max_depth" value="6"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="40"/>
        <string name="fov_axis" value="y"/>
        <float name="shutter_close" value="0.5"/>
        <transform name="to_world">
            <lookat origin="0, 1, 5" target="0, 1, 0" up="0, 1, 0"/>
            <translate x="0.5"/>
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

    <bsdf type="diffuse" id="red">
        <rgb name="reflectance" value="$red, 0.1, 0.1"/>
    </bsdf>
    <bsdf type="twosided" id="white">
        <bsdf type="diffuse">
            <float name="reflectance" value="0.8"/>
        </bsdf>
    </bsdf>
    <bsdf type="conductor" id="mirror">
        <string name="material" value="none"/>
    </bsdf>
    <bsdf type="conductor" id="metal">
        <rgb name="eta" value="0.2 0.9 1.1"/>
        <rgb name="k" value="3.9, 2.4, 2.2"/>
        <rgb name="specular_reflectance" value="0.9"/>
    </bsdf>
    <bsdf type="roughconductor" id="brushed">
        <string name="distribution" value="ggx"/>
        <float name="alpha" value="0.3"/>
    </bsdf>
    <bsdf type="roughconductor" id="rough_default"/>
    <bsdf type="dielectric" id="glass"/>
    <bsdf type="dielectric" id="water">
        <string name="int_ior" value="water"/>
        <float name="ext_ior" value="1.0"/>
    </bsdf>
    <bsdf type="twosided" id="twosided_ref">
        <ref id="red"/>
    </bsdf>

    <shape type="rectangle" id="floor">
        <transform name="to_world">
            <scale value="2"/>
            <rotate x="1" angle="-90"/>
        </transform>
        <ref id="white"/>
    </shape>
    <shape type="cube">
        <transform name="to_world">
            <scale x="0.5" y="1" z="0.5"/>
            <translate value="1, 1, 0"/>
        </transform>
        <boolean name="face_normals" value="true"/>
        <ref name="bsdf" id="red"/>
    </shape>
    <shape type="sphere">
        <point name="center" x="0" y="1" z="0"/>
        <float name="radius" value="0.5"/>
        <transform name="to_world">
            <translate x="-1"/>
        </transform>
        <ref id="glass"/>
    </shape>
    <shape type="disk">
        <boolean name="flip_normals" value="true"/>
        <transform name="to_world">
            <matrix value="0.5 0 0 0  0 0.5 0 2  0 0 0.5 0  0 0 0 1"/>
        </transform>
        <emitter type="area">
            <rgb name="radiance" value="10, 9, 8"/>
        </emitter>
    </shape>
    <shape type="ply">
        <string name="filename" value="meshes/tri.ply"/>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.2, 0.3, 0.4"/>
        </bsdf>
    </shape>
    <shape type="obj" id="quad">
        <string name="filename" value="meshes/quad.obj"/>
        <boolean name="face_normals" value="true"/>
        <bsdf type="roughconductor" id="quad_metal">
            <string name="distribution" value="beckmann"/>
            <float name="alpha_u" value="0.2"/>
            <float name="alpha_v" value="0.2"/>
        </bsdf>
    </shape>
    <shape type="obj">
        <string name="filename" value="meshes/quad.obj"/>
    </shape>

    <emitter type="point">
        <point name="position" value="1, 3, 1"/>
        <rgb name="intensity" value="5"/>
    </emitter>
    <emitter type="point">
        <transform name="to_world">
            <translate x="-2" y="3" z="0"/>
        </transform>
    </emitter>
    <emitter type="spot">
        <transform name="to_world">
            <lookat origin="0, 4, 0" target="0, 0, 0" up="0, 0, 1"/>
        </transform>
        <rgb name="intensity" value="20, 20, 20"/>
        <float name="cutoff_angle" value="30"/>
    </emitter>
    <emitter type="spot">
        <float name="beam_width" value="10"/>
    </emitter>
    <emitter type="constant">
        <rgb name="radiance" value="0.1, 0.2, 0.3"/>
    </emitter>
</scene>
