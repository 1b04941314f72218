"""GLSL sources for GLRenderer: the camera pass (rgb and z-depth in one target; normal and the extra channel in a
second, each only when asked for) and the UV-space pass."""

MAX_LIGHTS = 32

_SRGB = """
vec3 linear_to_srgb(vec3 c) {
    c = clamp(c, 0.0, 1.0);
    return mix(1.055 * pow(max(c, vec3(0.0031308)), vec3(1.0 / 2.4)) - 0.055, 12.92 * c, lessThanEqual(c, vec3(0.0031308)));
}
"""

def camera_program(shading: int, albedo: int, normals: bool = True, channel: int = 0) -> tuple[str, str]:
    """(vertex, fragment) source of the camera pass for one shading (0 unlit, 1 lambert, 2 emitter), albedo source
    (0 texture, 1 vertex colours, 2 constant), whether the normal is written, and the extra channel (0 no such
    output, 1 per-vertex values, 2 a texture at uv, 3 written as 0: a mesh without one in a pass that has it).
    Each variant interpolates only the inputs it reads and writes only the targets the pass has:
    location 0 = (rgb, z), location 1 = (normal, channel) with normals, else (channel) when there is one."""
    defines = (f"#define SHADING {shading}\n#define ALBEDO {albedo}\n#define NORMALS {int(bool(normals))}\n"
               f"#define CHANNEL {channel}\n")
    return (_CAMERA_VS.replace("#version 330\n", "#version 330\n" + defines),
            _CAMERA_FS.replace("#version 330\n", "#version 330\n" + defines))


_CAMERA_VS = """
#version 330
uniform mat4 cam_from_world;
uniform mat4 clip_from_cam;
in vec3 in_pos;
in vec3 in_normal;
in vec2 in_uv;
in vec3 in_color;
in float in_channel;
#if NORMALS == 1 || SHADING == 1
out vec3 v_normal;
#endif
out float v_z;
#if CHANNEL == 1
out float v_channel;
#endif
#if SHADING == 1
out vec3 v_world;
#endif
#if ALBEDO == 0 || CHANNEL == 2
out vec2 v_uv;
#endif
#if ALBEDO == 1
out vec3 v_color;
#endif
void main() {
    vec4 pc = cam_from_world * vec4(in_pos, 1.0);
#if NORMALS == 1 || SHADING == 1
    v_normal = in_normal;
#endif
    v_z = pc.z;
#if CHANNEL == 1
    v_channel = in_channel;
#endif
#if SHADING == 1
    v_world = in_pos;
#endif
#if ALBEDO == 0 || CHANNEL == 2
    v_uv = in_uv;
#endif
#if ALBEDO == 1
    v_color = in_color;
#endif
    gl_Position = clip_from_cam * pc;
}
""".lstrip()

_CAMERA_FS = """
#version 330
#define MAX_LIGHTS %d
uniform vec3 base_color;           // linear (textures and vertex colours are uploaded linear too)
uniform float emit_intensity;
uniform sampler2D tex;
uniform sampler2D channel_tex;        // linear, in .r
uniform int n_lights;
uniform vec4 light_pos[MAX_LIGHTS];   // xyz position; w: 0 directional, 1 point, 2 area
uniform vec4 light_dir[MAX_LIGHTS];   // directional: direction of travel; area: emitting normal; w: area
uniform vec4 light_val[MAX_LIGHTS];   // intensity / irradiance / radiance, linear RGB
uniform vec3 env_radiance;            // linear RGB, constant environment
#if NORMALS == 1 || SHADING == 1
in vec3 v_normal;
#endif
in float v_z;
#if SHADING == 1
in vec3 v_world;
#endif
#if ALBEDO == 0 || CHANNEL == 2
in vec2 v_uv;
#endif
#if ALBEDO == 1
in vec3 v_color;
#endif
#if CHANNEL == 1
in float v_channel;
#endif
layout(location = 0) out vec4 f_rgbz;     // rgb (sRGB), z (0 where the clear shows: no hit)
#if NORMALS == 1
layout(location = 1) out vec4 f_normal;   // normal, channel
#elif CHANNEL != 0
layout(location = 1) out float f_channel;
#endif
%s
float linear_to_srgb(float c) {
    return linear_to_srgb(vec3(c)).r;
}
void main() {
#if NORMALS == 1 || SHADING == 1
    vec3 n = normalize(v_normal);
    if (!gl_FrontFacing) n = -n;   // front_face is set so that gl_FrontFacing means "counter-clockwise seen from the camera"
#endif
#if ALBEDO == 0
    vec3 albedo = texture(tex, v_uv).rgb;  // linear
#elif ALBEDO == 1
    vec3 albedo = v_color;
#else
    vec3 albedo = base_color;
#endif
#if SHADING == 0
    vec3 rgb = linear_to_srgb(albedo);
#elif SHADING == 2
    vec3 rgb = linear_to_srgb(albedo * emit_intensity);
#else
    vec3 E = vec3(0.0);
    for (int i = 0; i < n_lights; ++i) {
        vec3 l;
        vec3 e;
        if (light_pos[i].w == 0.0) {
            l = -normalize(light_dir[i].xyz);
            e = light_val[i].rgb;
        } else {
            vec3 d = light_pos[i].xyz - v_world;
            float d2 = max(dot(d, d), 1e-12);
            l = d * inversesqrt(d2);
            e = light_val[i].rgb / d2;
            if (light_pos[i].w == 2.0) e *= light_dir[i].w * max(0.0, dot(normalize(light_dir[i].xyz), -l));
        }
        E += e * max(0.0, dot(n, l));
    }
    vec3 rgb = linear_to_srgb(albedo / 3.14159265358979 * E + albedo * env_radiance);
#endif
    f_rgbz = vec4(rgb, v_z);
#if CHANNEL == 1
    float channel = linear_to_srgb(v_channel);
#elif CHANNEL == 2
    float channel = linear_to_srgb(texture(channel_tex, v_uv).r);
#else
    float channel = 0.0;
#endif
#if NORMALS == 1
    f_normal = vec4(n, channel);
#elif CHANNEL != 0
    f_channel = channel;
#endif
}
""".lstrip() % (MAX_LIGHTS, _SRGB)

UV_VS = """
#version 330
in vec3 in_pos;
in vec3 in_normal;
in vec2 in_uv;
out vec3 v_world;
out vec3 v_normal;
void main() {
    v_world = in_pos;
    v_normal = in_normal;
    gl_Position = vec4(in_uv * 2.0 - 1.0, 0.0, 1.0);
}
"""

UV_FS = """
#version 330
in vec3 v_world;
in vec3 v_normal;
layout(location = 0) out vec4 f_pos;
layout(location = 1) out vec4 f_normal;
void main() {
    f_pos = vec4(v_world, 1.0);
    f_normal = vec4(normalize(v_normal), 1.0);
}
"""
