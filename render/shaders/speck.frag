#version 330 core
// ocusim forward-pass fragment shader of light-scattering points (render/shaders/speck.vert): the speck's colour,
// worked out once a point, blended over the scene as a screen (ONE_MINUS_DST_COLOR, ONE; alpha 0 leaves the
// framebuffer's alpha as it is).

flat in vec3 added;

out vec4 frag_color;

void main()
{
    frag_color = vec4(added, 0.0);
}
