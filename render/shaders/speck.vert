#version 330 core
// ocusim forward-pass vertex shader of light-scattering points: the stained vitreous' specks (render/vitreous.py),
// drawn after every other mesh as light added to what lies behind them (render/passes.py: blended
// ONE_MINUS_DST_COLOR, ONE, depth-tested against the scene, writing no depth). A speck is a white crystal that
// scatters the lamps' light towards the camera, from whichever side it comes (|n.l|, the normal turned to the
// camera, as mesh.vert's lamp_scalars lights a translucent sheet); no ambient term: outside the beams a speck adds
// (almost) nothing and never darkens what is behind it. Its colour is worked out here, once a point (a speck is a
// pixel or two across).
//
// The framebuffer holds display values (gamma 2: mesh.frag's square root), so a speck's linear light s cannot be
// added to the background's linear light by fixed-function blending. What it adds is sqrt(b0^2 + s) - b0: the
// increase it would make, in display values, on a background of display value b0 (SPECK_BACKGROUND, the dimmest
// the eye shows behind a speck: the retina in the ambient light); blended as a screen (src + dst (1 - src)), which
// takes the increase down where the background is brighter, as the exact sqrt(dst^2 + s) - dst does. Against that
// exact sum, on backgrounds from 0.1 to 0.8: within 3 grey levels for a speck at 1 % of white, 8 at 4-10 %, and up
// to 28 darker for the brightest (s 0.2-1: seen white on the beam's retina), where ONE, ONE of sqrt(s) was 15-74
// too bright at s 1-20 % (faint specks outside the beam's core showing grey); order-independent (a product of
// (1 - src)), and never below the background.

const float SPECK_BACKGROUND = 0.1;

layout(location = 0) in vec3 position;
layout(location = INST_M_LOC) in mat4 inst_m;

uniform mat4 M;
uniform mat4 VP;  // projection times view
uniform vec3 cam_pos;
uniform vec4 base_color_factor;
uniform vec3 diffuse_factor;  // 1 - metallic
uniform vec3 emissive_factor;
#if N_SPOT_LIGHTS > 0
uniform vec3 spot_position[N_SPOT_LIGHTS];
uniform vec3 spot_direction[N_SPOT_LIGHTS];
uniform vec3 spot_radiance[N_SPOT_LIGHTS];  // colour times intensity
uniform vec2 spot_cone[N_SPOT_LIGHTS];  // the beam: exp2(x (cos(angle to axis) - 1)) (render/light.py)
#endif

flat out vec3 added;  // display value added to the background (before the screen's (1 - dst))

void main()
{
    vec4 world = M * inst_m * vec4(position, 1.0);
    gl_Position = VP * world;
    vec3 n = normalize(cam_pos - world.xyz);
    vec3 e = vec3(0.0);
#if N_SPOT_LIGHTS > 0
    for (int i = 0; i < N_SPOT_LIGHTS; i++) {
        vec3 to_light = spot_position[i] - world.xyz;
        float dist2 = max(dot(to_light, to_light), 1e-6);
        vec3 l = to_light * inversesqrt(dist2);
        float cos_t = dot(spot_direction[i], -l);
        float beam = cos_t > 0.0 ? exp2(spot_cone[i].x * (cos_t - 1.0)) : 0.0;
        e += spot_radiance[i] * (beam / dist2 * abs(dot(n, l)));
    }
#endif
    vec3 s = e * (base_color_factor.rgb * diffuse_factor) + emissive_factor;
    const float b0 = SPECK_BACKGROUND;
    added = clamp(sqrt(b0 * b0 + max(s, vec3(0.0))) - b0, 0.0, 1.0);
}
