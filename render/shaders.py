"""GLSL sources of the rasterizer's programs (OpenGL 3.3 core).

Every vertex stage takes world positions ``in_pos`` and the camera as two uniforms,
``u_w2c`` (world to the OpenCV camera frame, :class:`jaxhand.Camera`'s ``world_to_camera``) and
``u_proj`` (:func:`jaxhand.camera.opengl_projection`), so that every program lands a point on
the pixel :func:`jaxhand.camera.project` gives. Fragment stages write the colour to location 0
and, where a program yields depth, the metric camera-frame z [m] to location 1 (or 0 for
depth-only targets).

Programs (vertex + fragment stage): ``VS_SURFACE_VERTEX + FS_SURFACE_VERTEX`` the shaded skin,
lit per vertex (Gouraud); ``VS_SURFACE_PIXEL + FS_SURFACE_PIXEL`` the same model per pixel
(Phong shading); ``VS_POS`` with ``FS_DEPTH_ONLY``, ``FS_MASK`` or ``FS_FLAT`` depth, mask and
one-colour lines; ``VS_POS + GS_WIDE_LINES + FS_FLAT`` lines of a width in pixels (bones);
``VS_MARKER + FS_MARKER`` round joint markers in pixels or metres.
"""

__all__ = [
    "SHADE", "VS_SURFACE_VERTEX", "FS_SURFACE_VERTEX", "VS_SURFACE_PIXEL", "FS_SURFACE_PIXEL", "VS_POS",
    "FS_MASK", "FS_DEPTH_ONLY", "FS_FLAT", "GS_WIDE_LINES", "VS_MARKER", "FS_MARKER",
]

SHADE = """
uniform vec3 u_color;
uniform float u_shaded;
// Two-sided Lambert + Blinn-Phong in the camera frame (x right, y down, z forward), lit by a key
// light above-left of the camera, a fill light to the right and an ambient term.
vec3 shade(vec3 nrm, vec3 pos) {
    vec3 vdir = normalize(-pos);
    float len = length(nrm);
    vec3 n = len > 0.0 ? nrm / len : vdir;
    if (dot(n, vdir) < 0.0) n = -n;
    const vec3 key = vec3(-0.29320, -0.46074, -0.83771);   // normalize(-0.35, -0.55, -1)
    const vec3 fill = vec3(0.50307, 0.20961, -0.83844);    // normalize(0.6, 0.25, -1)
    float diff = max(dot(n, key), 0.0);
    float diff2 = max(dot(n, fill), 0.0);
    float spec = pow(max(dot(n, normalize(key + vdir)), 0.0), 40.0);
    vec3 c = u_color * (0.22 + 0.68 * diff + 0.25 * diff2) + vec3(0.12 * spec);
    return mix(u_color, clamp(c, 0.0, 1.0), u_shaded);
}
"""

# Per-vertex lighting (Gouraud): the fragment stage only interpolates, which matters on software
# rasterizers (llvmpipe) where fragment work dominates.
VS_SURFACE_VERTEX = (
    """
#version 330
uniform mat4 u_w2c;
uniform mat4 u_proj;
in vec3 in_pos;
in vec3 in_normal;
out vec3 v_color;
out float v_z;
"""
    + SHADE
    + """
void main() {
    vec4 pc = u_w2c * vec4(in_pos, 1.0);
    v_z = pc.z;
    v_color = shade(mat3(u_w2c) * in_normal, pc.xyz);
    gl_Position = u_proj * pc;
}
"""
)

FS_SURFACE_VERTEX = """
#version 330
in vec3 v_color;
in float v_z;
layout(location = 0) out vec4 f_color;
layout(location = 1) out float f_depth;
void main() {
    f_color = vec4(v_color, 1.0);
    f_depth = v_z;
}
"""

# Per-pixel lighting (Phong shading).
VS_SURFACE_PIXEL = """
#version 330
uniform mat4 u_w2c;
uniform mat4 u_proj;
in vec3 in_pos;
in vec3 in_normal;
out vec3 v_pos;
out vec3 v_nrm;
void main() {
    vec4 pc = u_w2c * vec4(in_pos, 1.0);
    v_pos = pc.xyz;
    v_nrm = mat3(u_w2c) * in_normal;
    gl_Position = u_proj * pc;
}
"""

FS_SURFACE_PIXEL = (
    """
#version 330
in vec3 v_pos;
in vec3 v_nrm;
layout(location = 0) out vec4 f_color;
layout(location = 1) out float f_depth;
"""
    + SHADE
    + """
void main() {
    f_color = vec4(shade(v_nrm, v_pos), 1.0);
    f_depth = v_pos.z;
}
"""
)

VS_POS = """
#version 330
uniform mat4 u_w2c;
uniform mat4 u_proj;
in vec3 in_pos;
out float v_z;
void main() {
    vec4 pc = u_w2c * vec4(in_pos, 1.0);
    v_z = pc.z;
    gl_Position = u_proj * pc;
}
"""

FS_MASK = """
#version 330
layout(location = 0) out float f_mask;
void main() { f_mask = 1.0 / 255.0; }  // stored as the byte 1, read back as bool True
"""

FS_DEPTH_ONLY = """
#version 330
in float v_z;
layout(location = 0) out float f_depth;
void main() { f_depth = v_z; }
"""

FS_FLAT = """
#version 330
uniform vec3 u_color;
layout(location = 0) out vec4 f_color;
void main() { f_color = vec4(u_color, 1.0); }
"""

GS_WIDE_LINES = """
#version 330
layout(lines) in;
layout(triangle_strip, max_vertices = 4) out;
uniform vec2 u_viewport;
uniform float u_width;
void main() {
    vec4 a = gl_in[0].gl_Position;
    vec4 b = gl_in[1].gl_Position;
    if (a.w <= 0.0 || b.w <= 0.0) return;          // behind the camera
    vec2 pa = a.xy / a.w * 0.5 * u_viewport;
    vec2 pb = b.xy / b.w * 0.5 * u_viewport;
    vec2 d = pb - pa;
    float len = length(d);
    d = len > 0.0 ? d / len : vec2(1.0, 0.0);
    vec2 off = vec2(-d.y, d.x) * (0.5 * u_width) / (0.5 * u_viewport);
    gl_Position = vec4(a.xy + off * a.w, a.zw); EmitVertex();
    gl_Position = vec4(a.xy - off * a.w, a.zw); EmitVertex();
    gl_Position = vec4(b.xy + off * b.w, b.zw); EmitVertex();
    gl_Position = vec4(b.xy - off * b.w, b.zw); EmitVertex();
    EndPrimitive();
}
"""

VS_MARKER = """
#version 330
uniform mat4 u_w2c;
uniform mat4 u_proj;
uniform float u_focal;        // fy [px]
uniform float u_size;         // diameter: pixels (u_metric = 0) or metres (u_metric = 1)
uniform float u_metric;
uniform float u_max_size;
in vec3 in_pos;
in vec3 in_color;
out vec3 v_color;
out float v_z;
out float v_radius;           // [m], metric markers only
void main() {
    vec4 pc = u_w2c * vec4(in_pos, 1.0);
    v_color = in_color;
    v_z = pc.z;
    v_radius = 0.5 * u_size;
    float px = u_metric > 0.5 ? u_size * u_focal / max(pc.z, 1e-6) : u_size;
    gl_PointSize = clamp(px, 1.0, u_max_size);
    gl_Position = u_proj * pc;
}
"""

FS_MARKER = """
#version 330
uniform float u_metric;
uniform vec2 u_depth_ab;      // NDC z = a + b / z_camera
in vec3 v_color;
in float v_z;
in float v_radius;
layout(location = 0) out vec4 f_color;
void main() {
    vec2 d = 2.0 * gl_PointCoord - 1.0;
    float r2 = dot(d, d);
    if (r2 > 1.0) discard;
    float z = u_metric > 0.5 ? v_z - v_radius * sqrt(1.0 - r2) : v_z;  // front of the sphere
    gl_FragDepth = 0.5 * (u_depth_ab.x + u_depth_ab.y / max(z, 1e-6)) + 0.5;
    f_color = vec4(v_color, 1.0);
}
"""
