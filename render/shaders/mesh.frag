#version 330 core
// ocusim forward-pass fragment shader: Lambert diffuse plus a normalised Blinn-Phong lobe per spot light (per
// fragment, or interpolated from the vertices with VERTEX_LIGHTING), weak ambient, emission, and a display gamma of 2
// (square and square root: pow() is costly on a CPU rasteriser). Material constants that pyrender's shader derives
// per fragment (shininess, the lobe's normalisation, diffuse and f0) come precomputed as uniforms; SPECULAR is
// defined for glossy materials only (a CPU rasteriser runs both sides of a branch). At most two spot lights
// (MAX_SPOT_LIGHTS in render/passes.py).
//
// The lamps are light pipes: a beam with a smooth angular fall-off, I0 exp(-k (1 - cos theta)) (render/light.py;
// spot_cone.x is k / ln 2 for exp2), no hard rim. Their shadows are soft: SHADOW_TAPS hardware depth comparisons,
// each bilinear (a 2x2 PCF in one fetch), spread over the penumbra that the pipe's aperture throws from the blocker
// (spot_penumbra: (f a / 4, 1 / d_blocker); the spread in clip units is f a / 4 (w / d_blocker - 1) for a
// receiver at depth w along the lamp's axis).

// LIT_VERTEX_COLOR: a mesh lit per vertex that no shadow falls on, untextured and opaque (the iris and sclera; the
// vitreous' specks are speck.vert's) has its whole linear colour worked out per vertex and interpolated: one varying
// instead of the lamps' sixteen numbers, and the fragment only applies the display gamma (on llvmpipe the iris's and
// sclera's fragments, three quarters of a frame's, cost half as much). Set with #define, tested with #if: pyrender
// rewrites every #ifdef of a name it was not given. LAMPS_APART keeps the lamps apart (the benchmark's variant).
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

// GOURAUD_LAMPS (render/shaders/mesh.vert): bit i set where lamp i's terms of a mesh lit per fragment come
// interpolated from the vertices; its shadow stays per fragment.
#ifndef GOURAUD_LAMPS
#define GOURAUD_LAMPS 0
#endif

uniform vec4 base_color_factor;
uniform vec3 emissive_factor;
uniform vec3 diffuse_factor;  // 1 - metallic
uniform vec3 f0_factor;  // mix(0.04, base, metallic) without the texture
uniform float metallic;
uniform vec3 ambient_light;
#ifdef HAS_BASE_COLOR_TEX
uniform sampler2D base_color_texture;
#endif
#ifdef HAS_EMISSIVE_TEX
uniform sampler2D emissive_texture;
#endif

#if N_SPOT_LIGHTS > 0
#ifdef SPOT_LIGHT_SHADOWS
in vec4 shadow_coord[N_SPOT_LIGHTS];
uniform sampler2DShadow spot_shadow_map[N_SPOT_LIGHTS];
uniform vec2 spot_penumbra[N_SPOT_LIGHTS];
#endif
#endif

#ifdef VERTEX_LIGHTING
#if LIT_VERTEX_COLOR
in vec4 lit_color;
#elif N_SPOT_LIGHTS > 0
in vec3 lamp_diffuse[N_SPOT_LIGHTS];
in vec3 lamp_specular[N_SPOT_LIGHTS];
#endif
#else
#if (GOURAUD_LAMPS & 1) != 0
in vec2 gouraud0;
#endif
#if (GOURAUD_LAMPS & 2) != 0
in vec2 gouraud1;
#endif
uniform vec3 cam_pos;
uniform float shininess;
uniform float spec_norm;
#if N_SPOT_LIGHTS > 0
uniform vec3 spot_position[N_SPOT_LIGHTS];
uniform vec3 spot_direction[N_SPOT_LIGHTS];
uniform vec3 spot_radiance[N_SPOT_LIGHTS];
uniform vec2 spot_cone[N_SPOT_LIGHTS];
#endif
in vec3 frag_position;
#ifdef NORMAL_LOC
in vec3 frag_normal;
#endif
#endif

#ifdef TEXCOORD_0_LOC
in vec2 uv_0;
#endif
#ifdef COLOR_0_LOC
in vec4 color_multiplier;
#endif

#ifdef PREMULTIPLY
// Dual-source blending (ONE, SRC1_COLOR: render/passes.py): what the sheet adds, and what it lets through of what lies
// behind it, per channel: 1 - a (1 - T) for a sheet of alpha a whose dye passes T (sheet_transmittance; 0, the plain
// alpha blend's 1 - a, for an undyed one). A dye absorbs: a stained membrane darkens and tints what is behind it.
layout(location = 0, index = 0) out vec4 frag_color;
layout(location = 0, index = 1) out vec4 frag_transmit;
uniform vec3 sheet_transmittance;
#else
out vec4 frag_color;
#endif

#ifdef SPOT_LIGHT_SHADOWS
// The taps: the corners of one square (SHADOW_TAPS 4) or of two (8), or of four turned squares (16). The smallest square's corners lie 1.5 texels
// off along both axes (8 taps: every square a half-odd number of texels): the pairs of bilinear fetches then cancel
// a checkerboard exactly (a screen-door caster, a translucent sheet, shadows by its half with no pattern), whatever
// the fragment's place in the map.
const vec2 CORNER[4] = vec2[4](vec2(1.0, 1.0), vec2(-1.0, 1.0), vec2(-1.0, -1.0), vec2(1.0, -1.0));
// Behind the lamp or beyond its far plane nothing casts; outside its frustum the map's border (depth 1) compares
// as lit.
float lit_fraction(sampler2DShadow shadow_map, vec4 p, vec2 penumbra)
{
    if (!(p.w > 0.0 && p.z < p.w)) {
        return 1.0;
    }
    float size = float(textureSize(shadow_map, 0).x);
    // The penumbra's half-width in texels (at most 5 % of the map), the squares' half-sides a half-odd count.
    float r = min(penumbra.x * max(p.w * penumbra.y - 1.0, 0.0) / p.w, 0.05) * size;
    float s = 0.0;
#if SHADOW_TAPS >= 16
    // Sixteen taps: the corners of four squares, from 0.55 to 1.45 times the penumbra's 0.7 (the 4-tap dither's
    // range), each turned an eighth of a turn from the last, all four turned together by an angle dithered over the
    // map's sixteenth texels (every view of a point alike): a penumbra of sixteen levels, its bands a fine grain. A
    // screen-door caster's checkerboard shadows by its half on average, with a scatter of a few hundredths (8 taps
    // cancel it exactly). Within 1.5 texels, as the others: the square whose bilinear pairs cancel it. Every tap is
    // taken (a first square that agrees does not stand for the rest: a caster thinner than the squares would be
    // missed), which on llvmpipe costs what a branch of them did.
    float q = 0.7 * r;
    float texel = p.w / size;
    if (q <= 1.5) {
        for (int k = 0; k < 4; k++) {
            s += textureProj(shadow_map, vec4(p.xy + CORNER[k] * (1.5 * texel), p.zw));
        }
        return s * 0.25;
    }
    vec2 cell = floor(p.xy / p.w * (16.0 * size));
    float h = fract(52.9829189 * fract(dot(cell, vec2(0.06711056, 0.00583715))));
    vec2 u = normalize(vec2(1.0 - h, h));  // a turn of 0 to a quarter, without trigonometry
    mat2 turn = mat2(u.x, u.y, -u.y, u.x);
    const mat2 EIGHTH = mat2(0.70710678, 0.70710678, -0.70710678, 0.70710678);
    for (int j = 0; j < 4; j++) {
        float o = (1.45 - 0.3 * float(j)) * q * texel;
        for (int k = 0; k < 4; k++) {
            s += textureProj(shadow_map, vec4(p.xy + turn * CORNER[k] * o, p.zw));
        }
        turn = EIGHTH * turn;
    }
    return s * 0.0625;
#elif SHADOW_TAPS >= 8
    float o1 = (floor(max(0.5 * r, 1.0)) + 0.5) * p.w / size;
    float o2 = (floor(max(r, 2.0)) + 0.5) * p.w / size;
    for (int k = 0; k < 4; k++) {
        s += textureProj(shadow_map, vec4(p.xy + CORNER[k] * o1, p.zw));
        s += textureProj(shadow_map, vec4(p.xy + CORNER[k] * o2, p.zw));
    }
    return s * 0.125;
#else
    // Four taps make a penumbra of few levels: beyond the smallest square its size is dithered (interleaved
    // gradient noise over the map's quarter texels, so every view of a point dithers it alike), and the bands
    // become a fine grain.
    float q = 0.7 * r;
    vec2 cell = floor(p.xy / p.w * (4.0 * size));
    float o = q > 1.5 ? q * (0.55 + 0.9 * fract(52.9829189 * fract(dot(cell, vec2(0.06711056, 0.00583715)))))
                      : 1.5;
    o *= p.w / size;
    for (int k = 0; k < 4; k++) {
        s += textureProj(shadow_map, vec4(p.xy + CORNER[k] * o, p.zw));
    }
    return s * 0.25;
#endif
}
#endif

#ifdef SPOT_LIGHT_SHADOWS
// Two bilinear comparisons (2x2 PCFs) half a texel either side along x: for a lamp whose map is coarse enough that
// a texel spans its penumbra (the chandelier on a CPU rasteriser, ONE_TAP_MASK), its soft edge in two fetches; a
// pair a texel apart cancels a screen-door caster's checkerboard exactly, as the taps of lit_fraction do.
float lit_one_tap(sampler2DShadow shadow_map, vec4 p)
{
    if (!(p.w > 0.0 && p.z < p.w)) {
        return 1.0;
    }
    vec2 o = vec2(0.5 * p.w / float(textureSize(shadow_map, 0).x), 0.0);
    return 0.5 * (textureProj(shadow_map, vec4(p.xy + o, p.zw)) + textureProj(shadow_map, vec4(p.xy - o, p.zw)));
}
#endif

#if N_SPOT_LIGHTS > 0 && LIT_VERTEX_COLOR == 0
// Lamp i's light reflected towards the camera, unshadowed.
// The diffuse part is returned, the specular one added to ``spec`` (a translucent sheet's highlights are not
// dimmed by its alpha: PREMULTIPLY).
#ifdef VERTEX_LIGHTING
vec3 lamp(int i, vec3 diffuse, vec3 f0, inout vec3 spec)
{
    spec += lamp_specular[i] * f0;
    return lamp_diffuse[i] * diffuse;
}
#else
vec3 lamp(int i, vec3 n, vec3 v, vec3 diffuse, vec3 f0, inout vec3 spec)
{
    vec3 to_light = spot_position[i] - frag_position;
    float dist2 = max(dot(to_light, to_light), 1e-6);
    vec3 l = to_light * inversesqrt(dist2);
    float cos_t = dot(spot_direction[i], -l);
    float beam = cos_t > 0.0 ? exp2(spot_cone[i].x * (cos_t - 1.0)) : 0.0;
#ifdef PREMULTIPLY
    // A thin translucent sheet passes light through: lit from either side.
    vec3 e = spot_radiance[i] * (beam / dist2 * abs(dot(n, l)));
#else
    vec3 e = spot_radiance[i] * (beam / dist2 * max(dot(n, l), 0.0));
#endif
#ifdef SPECULAR
    vec3 h = normalize(l + v);
    spec += e * f0 * (pow(max(dot(n, h), 0.0), shininess) * spec_norm);
#endif
    return e * diffuse;
}

// Lamp i's terms interpolated from the vertices (GOURAUD_LAMPS): ``t`` its (diffuse, specular) over its radiance.
vec3 gouraud(int i, vec2 t, vec3 diffuse, vec3 f0, inout vec3 spec)
{
    spec += spot_radiance[i] * (t.y * f0);
    return spot_radiance[i] * (t.x * diffuse);
}
#endif
#endif

void main()
{
#if LIT_VERTEX_COLOR
    frag_color = vec4(sqrt(clamp(lit_color.rgb, 0.0, 1.0)), clamp(lit_color.a, 0.0, 1.0));
#else
    vec4 base = base_color_factor;
#ifdef HAS_BASE_COLOR_TEX
    vec4 texel = texture(base_color_texture, uv_0);
    base *= vec4(texel.rgb * texel.rgb, texel.a);
#endif
#ifdef COLOR_0_LOC
    base *= color_multiplier;
#endif
    vec3 diffuse = base.rgb * diffuse_factor;
    vec3 color = base.rgb * ambient_light;
    vec3 spec = vec3(0.0);

#if N_SPOT_LIGHTS > 0
#ifdef VERTEX_LIGHTING
#define LAMP(i) lamp(i, diffuse, f0_factor, spec)
#else
    vec3 f0 = mix(vec3(0.04), base.rgb, metallic);
#ifdef NORMAL_LOC
    vec3 n = normalize(frag_normal);
#else
    vec3 n = normalize(cam_pos - frag_position);
#endif
    if (!gl_FrontFacing) {
        n = -n;
    }
    vec3 v = normalize(cam_pos - frag_position);
#define LAMP(i) lamp(i, n, v, diffuse, f0, spec)
#endif
#if (GOURAUD_LAMPS & 1) != 0
#define LAMP0 gouraud(0, gouraud0, diffuse, f0, spec)
#else
#define LAMP0 LAMP(0)
#endif
#if (GOURAUD_LAMPS & 2) != 0
#define LAMP1 gouraud(1, gouraud1, diffuse, f0, spec)
#else
#define LAMP1 LAMP(1)
#endif
// Unrolled by hand: GLSL 3.30 indexes sampler arrays with constants only.
#define SHADOWED_BY(i) lit_fraction(spot_shadow_map[i], shadow_coord[i], spot_penumbra[i])
#define ONE_TAP_BY(i) lit_one_tap(spot_shadow_map[i], shadow_coord[i])
#ifdef SPOT_LIGHT_SHADOWS
// ONE_TAP_MASK: bit i set where lamp i takes lit_one_tap's pair of comparisons instead of SHADOW_TAPS.
#ifndef ONE_TAP_MASK
#define ONE_TAP_MASK 0
#endif
// SHADOW_MASK: bit i set where lamp i's shadow is looked up; a patch no caster's shadow reaches is drawn with the
// bit clear (render/footprint.py): lit whole, as a lit fraction of 1 would give, without the comparisons.
#ifndef SHADOW_MASK
#define SHADOW_MASK 3
#endif
#if (SHADOW_MASK & 1) != 0
#if (ONE_TAP_MASK & 1) != 0
    float lit0 = ONE_TAP_BY(0);
#else
    float lit0 = SHADOWED_BY(0);
#endif
    color += LAMP0 * lit0;
    spec *= lit0;
#else
    color += LAMP0;
#endif
#if N_SPOT_LIGHTS > 1
#if (SHADOW_MASK & 2) != 0
    vec3 spec0 = spec;
#if (ONE_TAP_MASK & 2) != 0
    float lit1 = ONE_TAP_BY(1);
#else
    float lit1 = SHADOWED_BY(1);
#endif
    color += LAMP1 * lit1;
    spec = spec0 + (spec - spec0) * lit1;
#else
    color += LAMP1;
#endif
#endif
#else
    color += LAMP0;
#if N_SPOT_LIGHTS > 1
    color += LAMP1;
#endif
#endif
#endif

    vec3 emissive = emissive_factor;
#ifdef HAS_EMISSIVE_TEX
    vec3 e = texture(emissive_texture, uv_0).rgb;
    emissive *= e * e;
#endif
    color += emissive;
#ifdef PREMULTIPLY
    // Blended as ONE, ONE_MINUS_SRC_ALPHA in display space: the sheet's own colour weighted by its alpha, its
    // highlights added whole.
    float a = clamp(base.a, 0.0, 1.0);
    // The highlights fade with the sheet at its edges (and a clear, unstained sheet shows none).
    spec *= min(8.0 * a, 1.0);
    vec3 body = sqrt(clamp(color, 0.0, 1.0));
    frag_color = vec4(a * body + (sqrt(clamp(color + spec, 0.0, 1.0)) - body), a);
    frag_transmit = vec4(1.0 - a * (1.0 - sheet_transmittance), 1.0 - a);
#else
    frag_color = vec4(sqrt(clamp(color + spec, 0.0, 1.0)), clamp(base.a, 0.0, 1.0));
#endif
#endif
}
