#version 330 core
// ocusim shadow-map pass: depth only; the colour output is unused.
out vec4 frag_color;

void main()
{
    frag_color = vec4(1.0);
}
