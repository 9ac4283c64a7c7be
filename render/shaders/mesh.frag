#version 330 core
// ocusim forward-pass fragment shader: Lambert diffuse plus a normalised Blinn-Phong lobe per light (skipped for
// matte surfaces), the spot lights' shadows by one hardware depth comparison with bilinear filtering (a 2x2 PCF;
// pyrender's shader takes a 3x3 PCF of hand-filtered taps, 36 fetches), weak ambient, emission, and a display gamma
// of 2 (square and square root: pow() is costly on a CPU rasteriser). Uniform names are pyrender's, so its renderer
// binds them unchanged.

struct SpotLight {
    vec3 color;
    float intensity;
    float range;
    vec3 position;
    vec3 direction;
    float light_angle_scale;
    float light_angle_offset;
#ifdef SPOT_LIGHT_SHADOWS
    sampler2DShadow shadow_map;
    mat4 light_matrix;
#endif
};

struct DirectionalLight {
    vec3 color;
    float intensity;
    vec3 direction;
};

struct PointLight {
    vec3 color;
    float intensity;
    float range;
    vec3 position;
};

struct Material {
    vec3 emissive_factor;
    vec4 base_color_factor;
    float metallic_factor;
    float roughness_factor;
#ifdef HAS_BASE_COLOR_TEX
    sampler2D base_color_texture;
#endif
#ifdef HAS_EMISSIVE_TEX
    sampler2D emissive_texture;
#endif
};

uniform Material material;
uniform PointLight point_lights[MAX_POINT_LIGHTS];
uniform int n_point_lights;
uniform DirectionalLight directional_lights[MAX_DIRECTIONAL_LIGHTS];
uniform int n_directional_lights;
uniform SpotLight spot_lights[MAX_SPOT_LIGHTS];
uniform int n_spot_lights;
uniform vec3 cam_pos;
uniform vec3 ambient_light;

in vec3 frag_position;
#ifdef NORMAL_LOC
in vec3 frag_normal;
#endif
#ifdef TEXCOORD_0_LOC
in vec2 uv_0;
#endif
#ifdef COLOR_0_LOC
in vec4 color_multiplier;
#endif

out vec4 frag_color;

// Depth bias in normalised light depth; the shadow pass also applies a slope-scaled polygon offset.
const float SHADOW_BIAS = 2e-5;

#ifdef SPOT_LIGHT_SHADOWS
float lit_fraction(mat4 light_matrix, sampler2DShadow shadow_map)
{
    vec4 p = light_matrix * vec4(frag_position, 1.0);
    if (p.w <= 0.0) {
        return 1.0;
    }
    vec3 q = p.xyz / p.w * 0.5 + 0.5;
    if (q.z >= 1.0) {
        return 1.0;
    }
    // The texture's border compares as lit: outside the light's frustum nothing casts.
    return texture(shadow_map, vec3(q.xy, q.z - SHADOW_BIAS));
}
#endif

vec3 shade(vec3 n, vec3 v, vec3 l, vec3 radiance, vec3 diffuse, vec3 f0, float shininess)
{
    float nl = max(dot(n, l), 0.0);
    if (shininess < 8.0) {
        return radiance * nl * diffuse;
    }
    vec3 h = normalize(l + v);
    float spec = pow(max(dot(n, h), 0.0), shininess) * (shininess + 8.0) / 25.13;
    return radiance * nl * (diffuse + f0 * spec);
}

void main()
{
    vec4 base = material.base_color_factor;
#ifdef HAS_BASE_COLOR_TEX
    vec4 texel = texture(material.base_color_texture, uv_0);
    base *= vec4(texel.rgb * texel.rgb, texel.a);
#endif
#ifdef COLOR_0_LOC
    base *= color_multiplier;
#endif
    float metallic = clamp(material.metallic_factor, 0.0, 1.0);
    float alpha = max(material.roughness_factor * material.roughness_factor, 0.03);
    float shininess = clamp(2.0 / (alpha * alpha) - 2.0, 1.0, 1024.0);
    vec3 diffuse = base.rgb * (1.0 - metallic);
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
    vec3 color = base.rgb * ambient_light;

    for (int i = 0; i < n_spot_lights; i++) {
        vec3 to_light = spot_lights[i].position - frag_position;
        float dist2 = max(dot(to_light, to_light), 1e-6);
        vec3 l = to_light * inversesqrt(dist2);
        float cone = clamp(dot(spot_lights[i].direction, -l) * spot_lights[i].light_angle_scale
                           + spot_lights[i].light_angle_offset, 0.0, 1.0);
        vec3 radiance = spot_lights[i].color * spot_lights[i].intensity * cone * cone / dist2;
        vec3 c = shade(n, v, l, radiance, diffuse, f0, shininess);
#ifdef SPOT_LIGHT_SHADOWS
        if (dot(c, c) > 0.0) {
            c *= lit_fraction(spot_lights[i].light_matrix, spot_lights[i].shadow_map);
        }
#endif
        color += c;
    }
    for (int i = 0; i < n_directional_lights; i++) {
        vec3 radiance = directional_lights[i].color * directional_lights[i].intensity;
        color += shade(n, v, -directional_lights[i].direction, radiance, diffuse, f0, shininess);
    }
    for (int i = 0; i < n_point_lights; i++) {
        vec3 to_light = point_lights[i].position - frag_position;
        float dist2 = max(dot(to_light, to_light), 1e-6);
        vec3 radiance = point_lights[i].color * point_lights[i].intensity / dist2;
        color += shade(n, v, to_light * inversesqrt(dist2), radiance, diffuse, f0, shininess);
    }

    vec3 emissive = material.emissive_factor;
#ifdef HAS_EMISSIVE_TEX
    vec3 e = texture(material.emissive_texture, uv_0).rgb;
    emissive *= e * e;
#endif
    color += emissive;
    frag_color = vec4(sqrt(clamp(color, 0.0, 1.0)), clamp(base.a, 0.0, 1.0));
}
