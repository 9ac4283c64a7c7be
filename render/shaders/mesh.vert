#version 330 core
// ocusim forward-pass vertex shader. Attribute locations follow pyrender's primitive layout. Poses are rigid (no
// scale), so the normal matrix is the rotation part of the model matrix.
//
// Every spot light's shadow-map coordinate is computed here: it is a linear function of the position, so its
// perspective-correct interpolation is exact and the fragment shader only divides and compares. With
// VERTEX_LIGHTING the lamps' diffuse and specular terms are computed here too (Gouraud shading): the dense, matte
// meshes of the eye (retina, iris, sclera) are tessellated finely enough that the spot's cone and fall-off
// interpolate smoothly, and it takes the lighting out of the fragment shader, which on a CPU rasteriser is the
// cost that counts (the shadow stays per fragment, so it is as sharp as the shadow map).

// LIT_VERTEX_COLOR (as in mesh.frag): a mesh lit per vertex that no shadow falls on, untextured and opaque (the iris
// and sclera; the vitreous' specks are speck.vert's) has its whole linear colour worked out per vertex and
// interpolated: one varying instead of the lamps' sixteen numbers, and the fragment only applies the display gamma
// (on llvmpipe the iris's and sclera's fragments, three quarters of a frame's, cost half as much). Set with #define,
// tested with #if: pyrender rewrites every #ifdef of a name it was not given. LAMPS_APART keeps the lamps apart (the
// benchmark's variant).
#define LIT_VERTEX_COLOR 0
#ifdef VERTEX_LIGHTING
#ifndef SPOT_LIGHT_SHADOWS
#ifndef HAS_BASE_COLOR_TEX
#ifndef HAS_EMISSIVE_TEX
#ifndef PREMULTIPLY
#ifndef LAMPS_APART
#undef LIT_VERTEX_COLOR
#define LIT_VERTEX_COLOR 1
#endif
#endif
#endif
#endif
#endif
#endif

// GOURAUD_LAMPS: bit i set where lamp i's diffuse and specular terms of a mesh lit per fragment are worked out
// here and interpolated (``gouraudN``: two numbers, times the lamp's radiance in mesh.frag; the shadow stays
// per fragment): a wide lamp, far
// from a finely tessellated mesh (the chandelier on the retina), whose terms vary little over a triangle. On a CPU
// rasteriser its lighting per fragment was a seventh of a frame's time.
#ifndef GOURAUD_LAMPS
#define GOURAUD_LAMPS 0
#endif
#define PER_VERTEX 0
#ifdef VERTEX_LIGHTING
#undef PER_VERTEX
#define PER_VERTEX 1
#endif

layout(location = 0) in vec3 position;
#ifdef NORMAL_LOC
layout(location = NORMAL_LOC) in vec3 normal;
#endif
#ifdef TEXCOORD_0_LOC
layout(location = TEXCOORD_0_LOC) in vec2 texcoord_0;
#endif
#ifdef COLOR_0_LOC
layout(location = COLOR_0_LOC) in vec4 color_0;
#endif
layout(location = INST_M_LOC) in mat4 inst_m;

uniform mat4 M;
uniform mat4 VP;  // projection times view

#if N_SPOT_LIGHTS > 0
#ifdef SPOT_LIGHT_SHADOWS
uniform mat4 spot_shadow_matrix[N_SPOT_LIGHTS];  // world -> shadow-map texture coordinates (bias included)
out vec4 shadow_coord[N_SPOT_LIGHTS];
#endif
#endif

#ifdef VERTEX_LIGHTING
uniform vec3 cam_pos;
uniform float shininess;  // Blinn-Phong exponent (SPECULAR: 8 or more; below, the surface is matte)
uniform float spec_norm;
#if N_SPOT_LIGHTS > 0
uniform vec3 spot_position[N_SPOT_LIGHTS];
uniform vec3 spot_direction[N_SPOT_LIGHTS];
uniform vec3 spot_radiance[N_SPOT_LIGHTS];  // colour times intensity
uniform vec2 spot_cone[N_SPOT_LIGHTS];  // the beam: exp2(x (cos(angle to axis) - 1)) (render/light.py)
#if LIT_VERTEX_COLOR == 0
out vec3 lamp_diffuse[N_SPOT_LIGHTS];  // irradiance times n.l
out vec3 lamp_specular[N_SPOT_LIGHTS];  // the lobe, times f0 in the fragment shader
#endif
#endif
#if LIT_VERTEX_COLOR
uniform vec4 base_color_factor;
uniform vec3 emissive_factor;
uniform vec3 diffuse_factor;
uniform vec3 f0_factor;
uniform vec3 ambient_light;
out vec4 lit_color;  // linear, before the display gamma
#endif
#else
out vec3 frag_position;
#ifdef NORMAL_LOC
out vec3 frag_normal;
#endif
#if N_SPOT_LIGHTS > 0 && GOURAUD_LAMPS != 0
uniform vec3 cam_pos;
uniform float shininess;
uniform float spec_norm;
uniform vec3 spot_position[N_SPOT_LIGHTS];
uniform vec3 spot_direction[N_SPOT_LIGHTS];
uniform vec3 spot_radiance[N_SPOT_LIGHTS];
uniform vec2 spot_cone[N_SPOT_LIGHTS];
// (diffuse, specular) over the lamp's radiance: two numbers where its terms are six.
#if (GOURAUD_LAMPS & 1) != 0
out vec2 gouraud0;
#endif
#if (GOURAUD_LAMPS & 2) != 0
out vec2 gouraud1;
#endif
#endif
#endif

#ifdef TEXCOORD_0_LOC
out vec2 uv_0;
#endif
#ifdef COLOR_0_LOC
out vec4 color_multiplier;
#endif

#if N_SPOT_LIGHTS > 0 && (PER_VERTEX != 0 || GOURAUD_LAMPS != 0)
// Lamp i at ``p`` with normal ``n``, seen from direction ``v``: (its irradiance times n.l, its Blinn-Phong lobe
// before f0), both over its radiance (a lamp's terms are its colour times these); ``either_side``: lit from behind
// as from the front (|n.l|), as mesh.frag lights a translucent sheet per fragment.
vec2 lamp_scalars(int i, vec3 p, vec3 n, vec3 v, bool either_side)
{
    vec3 to_light = spot_position[i] - p;
    float dist2 = max(dot(to_light, to_light), 1e-6);
    vec3 l = to_light * inversesqrt(dist2);
    float cos_t = dot(spot_direction[i], -l);
    float beam = cos_t > 0.0 ? exp2(spot_cone[i].x * (cos_t - 1.0)) : 0.0;
    float ndl = dot(n, l);
    float e = beam / dist2 * (either_side ? abs(ndl) : max(ndl, 0.0));
#ifdef SPECULAR
    vec3 h = normalize(l + v);
    return vec2(e, e * (pow(max(dot(n, h), 0.0), shininess) * spec_norm));
#else
    return vec2(e, 0.0);
#endif
}
#endif

void main()
{
    mat4 model = M * inst_m;
    vec4 world = model * vec4(position, 1.0);
    gl_Position = VP * world;
#if N_SPOT_LIGHTS > 0
#ifdef SPOT_LIGHT_SHADOWS
    for (int i = 0; i < N_SPOT_LIGHTS; i++) {
        shadow_coord[i] = spot_shadow_matrix[i] * world;
    }
#endif
#endif
#ifdef VERTEX_LIGHTING
#ifdef NORMAL_LOC
    vec3 n = normalize(mat3(model) * normal);
#else
    vec3 n = normalize(cam_pos - world.xyz);
#endif
    vec3 diffuse_sum = vec3(0.0);
    vec3 specular_sum = vec3(0.0);
#if N_SPOT_LIGHTS > 0
    vec3 v = normalize(cam_pos - world.xyz);
    for (int i = 0; i < N_SPOT_LIGHTS; i++) {
        vec2 t = lamp_scalars(i, world.xyz, n, v, false);
        vec3 e = spot_radiance[i] * t.x;
        vec3 s = spot_radiance[i] * t.y;
#if LIT_VERTEX_COLOR
        diffuse_sum += e;
        specular_sum += s;
#else
        lamp_diffuse[i] = e;
        lamp_specular[i] = s;
#endif
    }
#endif
#if LIT_VERTEX_COLOR
    // mesh.frag's sum: ambient, each lamp's diffuse and specular, emission.
    vec4 base = base_color_factor;
#ifdef COLOR_0_LOC
    base *= color_0;
#endif
    vec3 c = base.rgb * ambient_light + diffuse_sum * (base.rgb * diffuse_factor) + emissive_factor;
    lit_color = vec4(c + specular_sum * f0_factor, base.a);
#endif
#else
    frag_position = world.xyz;
#ifdef NORMAL_LOC
    frag_normal = mat3(model) * normal;
#endif
#if N_SPOT_LIGHTS > 0 && GOURAUD_LAMPS != 0
#ifdef NORMAL_LOC
    vec3 gn = normalize(frag_normal);
#else
    vec3 gn = normalize(cam_pos - world.xyz);
#endif
    vec3 gv = normalize(cam_pos - world.xyz);
#ifdef PREMULTIPLY
    bool either_side = true;
#else
    bool either_side = false;
#endif
#ifdef GOURAUD_FACING
    // Two-sided (a sheet): the side the camera sees, as mesh.frag turns it by gl_FrontFacing (the same side
    // wherever the sheet is not seen edge-on).
    if (dot(gn, gv) < 0.0) {
        gn = -gn;
    }
#endif
#if (GOURAUD_LAMPS & 1) != 0
    gouraud0 = lamp_scalars(0, world.xyz, gn, gv, either_side);
#endif
#if (GOURAUD_LAMPS & 2) != 0
    gouraud1 = lamp_scalars(1, world.xyz, gn, gv, either_side);
#endif
#endif
#endif
#ifdef TEXCOORD_0_LOC
    uv_0 = texcoord_0;
#endif
#ifdef COLOR_0_LOC
    color_multiplier = color_0;
#endif
}
