#version 330 core
// ocusim shadow-map pass: positions only.
layout(location = 0) in vec3 position;
layout(location = INST_M_LOC) in mat4 inst_m;

uniform mat4 M;
uniform mat4 VP;  // projection times view

void main()
{
    gl_Position = VP * M * inst_m * vec4(position, 1.0);
}
