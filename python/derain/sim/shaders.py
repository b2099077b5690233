"""GLSL for the renderer.

A deferred pipeline: the geometry pass writes weather-independent surface data (materials, normals,
sun visibility) once per frame; a full-screen pass lights it (and draws the sky) once per weather;
rain streaks are drawn over that, tested against the scene depth.
"""

COMMON = """
#version 330
uniform vec3 u_sun_dir;
uniform float u_sun;
uniform float u_ambient;
uniform float u_overcast;
uniform float u_fog;
uniform float u_wet;
uniform float u_desat;
uniform float u_exposure;
uniform vec3 u_eye;

float hash(vec2 p) { return fract(sin(dot(p, vec2(127.1, 311.7))) * 43758.5453); }
float vnoise(vec2 p) {
    vec2 i = floor(p); vec2 f = fract(p); f = f * f * (3.0 - 2.0 * f);
    return mix(mix(hash(i), hash(i + vec2(1, 0)), f.x),
               mix(hash(i + vec2(0, 1)), hash(i + vec2(1, 1)), f.x), f.y);
}
float fbm(vec2 p) { return 0.57 * vnoise(p) + 0.29 * vnoise(p * 2.03) + 0.14 * vnoise(p * 4.01); }
vec3 lin(vec3 c) { return pow(c, vec3(2.2)); }

vec3 sky_base(vec3 d) {
    float h = clamp(d.z, -0.2, 1.0);
    vec3 clear = mix(lin(vec3(0.70, 0.80, 0.92)), lin(vec3(0.24, 0.45, 0.82)), pow(max(h, 0.0), 0.55));
    vec3 over = mix(lin(vec3(0.58, 0.60, 0.62)), lin(vec3(0.46, 0.48, 0.51)), pow(max(h, 0.0), 0.7));
    return mix(clear, over, u_overcast);
}
vec3 sky(vec3 d) {
    float h = clamp(d.z, -0.2, 1.0);
    vec3 zenith = lin(vec3(0.24, 0.45, 0.82));
    vec3 horizon = lin(vec3(0.70, 0.80, 0.92));
    vec3 clear = mix(horizon, zenith, pow(max(h, 0.0), 0.55));
    float sd = max(dot(d, u_sun_dir), 0.0);
    clear += vec3(1.0, 0.95, 0.85) * (pow(sd, 900.0) * 30.0 + pow(sd, 12.0) * 0.25);
    vec2 cp = d.xy / max(d.z, 0.05) * 1.3;
    float cl = smoothstep(0.55, 0.85, fbm(cp + 3.1)) * smoothstep(0.0, 0.15, h);
    clear = mix(clear, lin(vec3(0.96)), cl * 0.85);
    vec3 grey_h = lin(vec3(0.58, 0.60, 0.62));
    vec3 grey_z = lin(vec3(0.46, 0.48, 0.51));
    vec3 over = mix(grey_h, grey_z, pow(max(h, 0.0), 0.7));
    over *= 0.82 + 0.3 * fbm(cp * 0.8 + 7.0);
    return mix(clear, over, u_overcast);
}
vec3 fog_colour() { return mix(lin(vec3(0.72, 0.80, 0.90)), lin(vec3(0.54, 0.56, 0.58)), u_overcast); }
vec3 finish(vec3 c) {
    float l = dot(c, vec3(0.2126, 0.7152, 0.0722));
    c = mix(c, vec3(l), u_desat);
    c = 1.0 - exp(-c * u_exposure);
    return pow(clamp(c, 0.0, 1.0), vec3(1.0 / 2.2));
}
"""

SKY_VS = """
#version 330
in vec2 in_xy;
out vec2 v_xy;
void main() { v_xy = in_xy; gl_Position = vec4(in_xy, 0.9999, 1.0); }
"""

SCENE_VS = """
#version 330
uniform mat4 u_vp;
uniform vec3 u_offset;
in vec3 in_pos; in vec3 in_normal; in vec3 in_color; in vec2 in_uv; in float in_mat; in vec4 in_extra;
out vec3 v_pos; out vec3 v_normal; out vec3 v_color; out vec2 v_uv; flat out int v_mat; out vec4 v_extra;
void main() {
    v_pos = in_pos + u_offset; v_normal = in_normal; v_color = in_color; v_uv = in_uv;
    v_mat = int(in_mat + 0.5); v_extra = in_extra;
    gl_Position = u_vp * vec4(v_pos, 1.0);
}
"""

GBUFFER_FS = (
    COMMON
    + """
in vec3 v_pos; in vec3 v_normal; in vec3 v_color; in vec2 v_uv; flat in int v_mat; in vec4 v_extra;
layout(location = 0) out vec4 g_albedo_gloss;
layout(location = 1) out vec4 g_normal_spec;
layout(location = 2) out vec4 g_pos_emissive;
layout(location = 3) out vec4 g_ao_wet_puddle_sun;
uniform sampler2DShadow u_shadow_map;
uniform mat4 u_light_vp;
uniform float u_shadow_on;  // 0 for the camera-centred skyline

float sun_visibility(vec3 n) {
    if (u_shadow_on < 0.5) return 1.0;
    vec4 p = u_light_vp * vec4(v_pos + n * 0.08, 1.0);
    vec3 q = p.xyz / p.w * 0.5 + 0.5;
    if (any(lessThan(q.xy, vec2(0.0))) || any(greaterThan(q.xy, vec2(1.0)))) return 1.0;
    float t = 1.0 / 2048.0;
    float bias = 0.0015;
    float v = texture(u_shadow_map, vec3(q.xy + vec2(-t, -t), q.z - bias))
            + texture(u_shadow_map, vec3(q.xy + vec2(t, -t), q.z - bias))
            + texture(u_shadow_map, vec3(q.xy + vec2(-t, t), q.z - bias))
            + texture(u_shadow_map, vec3(q.xy + vec2(t, t), q.z - bias));
    return v * 0.25;
}

float band(float x, float centre, float half_w) {
    float fw = max(fwidth(x), 1e-4);
    float d = abs(x - centre);
    // coverage of a line of width 2*half_w by a pixel of width fw, kept soft for distant lines
    return clamp((half_w + 0.5 * fw - d) / fw, 0.0, 1.0) * min(1.0, 2.0 * half_w / fw + 0.15);
}

void main() {
    vec3 n = normalize(v_normal);
    vec3 V = normalize(u_eye - v_pos);
    if (dot(n, V) < 0.0) n = -n;
    vec3 albedo = lin(v_color);
    float gloss = 0.0;      // how mirror-like when wet
    float spec = 0.0;       // sun highlight strength
    float emissive = 0.0;
    float ao = 1.0;
    float wet_surface = step(0.8, n.z);
    vec2 w = v_pos.xy;
    if (v_mat == 1) {           // road with markings
        // extra = lanes per side, lane width, centre style, markings on
        float g = fbm(w * 0.9);
        albedo *= 0.85 + 0.3 * g;
        albedo *= 1.0 - 0.12 * smoothstep(0.55, 0.8, fbm(w * 0.08 + 11.0));
        float x = v_uv.x, s = v_uv.y;
        float lanes = v_extra.x, lw = v_extra.y, style = v_extra.z, on = v_extra.w;
        float hw = abs(x);
        float white = 0.0, yellow = 0.0;
        float edge = lanes * lw;
        white += band(hw, edge, 0.08);
        float dash = step(fract(s / 12.0), 0.33);
        for (int k = 1; k < 4; k++) {
            if (float(k) < lanes) white += band(hw, float(k) * lw, 0.075) * dash;
        }
        if (style < 0.5) white += band(x, 0.0, 0.07) * step(fract(s / 9.0), 0.4);
        else if (style < 1.5) yellow += band(hw, 0.14, 0.06);
        vec3 paint = lin(vec3(0.93, 0.93, 0.90)) * clamp(white, 0.0, 1.0) * on;
        vec3 ypaint = lin(vec3(0.90, 0.72, 0.18)) * clamp(yellow, 0.0, 1.0) * on;
        float m = clamp((white + yellow) * on, 0.0, 1.0);
        albedo = mix(albedo, (paint + ypaint) / max(m, 1e-3), m * 0.95);
        gloss = mix(1.0, 0.5, m);
        spec = 0.1;
    } else if (v_mat == 2) {    // facade with a window grid
        // extra = window spacing, floor height, window share, all-glass
        float vert = 1.0 - step(0.5, abs(n.z));
        float fu = fract(v_uv.x / v_extra.x), fv = fract(v_uv.y / v_extra.y);
        float share = sqrt(v_extra.z);
        float win = step(0.5 - share / 2.0, fu) * step(fu, 0.5 + share / 2.0)
                  * step(0.5 - share / 2.0, fv) * step(fv, 0.5 + share / 2.0)
                  * step(v_extra.y * 0.9, v_uv.y) * vert;
        if (v_extra.w > 0.5) win = max(win, vert * step(v_extra.y * 0.9, v_uv.y) * 0.85);
        float lit = hash(floor(vec2(v_uv.x / v_extra.x, v_uv.y / v_extra.y)) + floor(w * 0.01));
        vec3 glass = lin(vec3(0.10, 0.13, 0.16)) * (0.7 + 0.6 * lit);
        albedo = mix(albedo * (0.9 + 0.2 * vnoise(v_uv * 0.5)), glass, win);
        gloss = win * 0.9;
        spec = win * 1.5;
        ao = mix(0.55, 1.0, clamp(v_pos.z / 3.0, 0.0, 1.0));
        if (v_uv.y < 0.5 && vert > 0.5) albedo *= 0.7;
    } else if (v_mat == 3) {    // ground / grass / hill
        float g = fbm(w * 0.05), g2 = fbm(w * 0.6);
        albedo *= 0.75 + 0.45 * g;
        albedo = mix(albedo, lin(vec3(0.42, 0.36, 0.27)), smoothstep(0.6, 0.85, fbm(w * 0.02 + 5.0)) * 0.6);
        albedo *= 0.9 + 0.2 * g2;
        if (v_extra.x > 0.5)
            albedo = mix(albedo, lin(vec3(0.45, 0.43, 0.40)), smoothstep(0.35, 0.9, 1.0 - n.z));
        gloss = 0.05;
    } else if (v_mat == 4) {    // sidewalk slabs
        vec2 t = fract(v_uv / vec2(1.5, 1.5));
        float joint = max(band(t.x, 0.0, 0.02) + band(t.x, 1.0, 0.02),
                          band(t.y, 0.0, 0.02) + band(t.y, 1.0, 0.02));
        albedo *= (0.9 + 0.15 * hash(floor(v_uv / 1.5))) * (1.0 - 0.35 * clamp(joint, 0.0, 1.0));
        gloss = 0.6;
    } else if (v_mat == 5) {    // water
        vec2 rp = w * 0.35;
        n = normalize(vec3((vnoise(rp) - 0.5) * 0.15, (vnoise(rp + 9.0) - 0.5) * 0.15, 1.0));
        gloss = 1.6;
        spec = 2.0;
        wet_surface = 1.0;
    } else if (v_mat == 6) {    // field: crop rows; extra = row direction (2), row period
        float r = dot(w, v_extra.xy) / v_extra.z;
        albedo *= 0.75 + 0.35 * smoothstep(0.3, 0.7, abs(fract(r) - 0.5) * 2.0);
        albedo *= 0.85 + 0.3 * fbm(w * 0.04);
        gloss = 0.05;
    } else if (v_mat == 7) {    // light source
        emissive = 1.0;
    } else if (v_mat == 8) {    // foliage
        albedo *= 0.7 + 0.5 * vnoise(v_uv * 1.7 + v_pos.z);
        ao = mix(0.6, 1.0, clamp(0.5 + 0.5 * n.z, 0.0, 1.0));
        wet_surface = 0.0;
    } else if (v_mat == 9) {    // metal
        spec = 1.0;
        gloss = 0.3;
    } else if (v_mat == 10) {   // flat roof
        albedo *= 0.85 + 0.2 * fbm(v_uv * 0.3);
        gloss = 0.4;
    }

    // weather-independent parts of the wet look and of the sunlight, finished per weather
    float puddle_mask = smoothstep(0.62, 0.7, fbm(w * 0.18 + 2.0));
    float sun_vis = 1.0;
    if (max(dot(n, u_sun_dir), 0.0) > 0.0 && emissive < 0.5) sun_vis = sun_visibility(n);
    g_albedo_gloss = vec4(albedo, gloss);
    g_normal_spec = vec4(n, spec);
    g_pos_emissive = vec4(v_pos, emissive);
    g_ao_wet_puddle_sun = vec4(ao, wet_surface, puddle_mask, sun_vis);
}
"""
)

LIGHT_FS = (
    COMMON
    + """
uniform mat4 u_inv_vp;
uniform float u_shadow_on;
uniform sampler2D u_g0;
uniform sampler2D u_g1;
uniform sampler2D u_g2;
uniform sampler2D u_g3;
uniform sampler2D u_gdepth;
in vec2 v_xy;
out vec4 frag;

vec3 sky_pixel() {
    vec4 p = u_inv_vp * vec4(v_xy, 1.0, 1.0);
    vec3 d = normalize(p.xyz / p.w - u_eye);
    vec3 c = sky(d) * (1.0 + 0.0 * u_sun);
    c = mix(c, fog_colour(), (1.0 - smoothstep(0.0, 0.25, d.z)) * 0.8 * u_overcast);
    return finish(c);
}

void main() {
    ivec2 px = ivec2(gl_FragCoord.xy);
    vec4 g2 = texelFetch(u_g2, px, 0);
    if (g2.w < -0.5) {  // no geometry: sky, at the depth the sky always had
        frag = vec4(sky_pixel(), 1.0);
        gl_FragDepth = 0.99995;
        return;
    }
    vec4 g0 = texelFetch(u_g0, px, 0), g1 = texelFetch(u_g1, px, 0), g3 = texelFetch(u_g3, px, 0);
    vec3 albedo = g0.rgb;
    float gloss = g0.a;
    vec3 n = g1.xyz;
    float spec = g1.w;
    vec3 v_pos = g2.xyz;
    float emissive = g2.w;
    float ao = g3.x, wet_surface = g3.y, puddle_mask = g3.z, sun_vis = g3.w;
    vec3 V = normalize(u_eye - v_pos);
    float wet = u_wet * wet_surface;
    // wet porous surfaces get darker; puddles form where the surface is low
    float puddle = puddle_mask * wet * step(0.5, gloss);
    albedo *= mix(1.0, 0.45, wet * clamp(gloss, 0.0, 1.0));
    float diffuse = max(dot(n, u_sun_dir), 0.0);
    if (diffuse > 0.0 && emissive < 0.5 && u_shadow_on > 0.5) diffuse *= sun_vis;
    vec3 sun_col = vec3(1.0, 0.96, 0.88) * 2.4 * u_sun;
    vec3 sky_amb = mix(lin(vec3(0.55, 0.65, 0.85)), lin(vec3(0.72, 0.73, 0.75)), u_overcast)
                   * 1.15 * u_ambient;
    vec3 ground_amb = lin(vec3(0.35, 0.33, 0.30)) * u_ambient;
    vec3 light = sun_col * diffuse + mix(ground_amb, sky_amb, 0.5 + 0.5 * n.z);
    vec3 c = albedo * light * ao;
    vec3 R = reflect(-V, n);
    float cos_v = max(dot(n, V), 0.0);
    float fres = 0.04 + 0.96 * pow(1.0 - cos_v, 5.0);
    float mirror = clamp(gloss * (0.08 + wet * 0.9) + puddle * 0.6, 0.0, 1.0);
    R.z = abs(R.z);
    c = mix(c, sky_base(R), fres * mirror);
    c += sun_col * pow(max(dot(R, u_sun_dir), 0.0), 80.0) * spec * (0.3 + wet) * 0.5;
    c = mix(c, albedo * 3.0, emissive);
    float dist = length(v_pos - u_eye);
    float f = 1.0 - exp(-u_fog * dist);
    c = mix(c, fog_colour(), f);
    frag = vec4(finish(c), 1.0);
    gl_FragDepth = texelFetch(u_gdepth, px, 0).r;
}
"""
)

RAIN_VS = """
#version 330
uniform mat4 u_vp;
uniform vec2 u_viewport;
uniform float u_focal;
in vec2 in_corner;            // x: 0 at the start .. 1 at the end, y: -1 .. 1 across
in vec3 in_p0; in vec3 in_p1; in float in_diameter; in float in_bright;
out float v_across; out float v_alpha; out float v_along;
void main() {
    vec4 c0 = u_vp * vec4(in_p0, 1.0);
    vec4 c1 = u_vp * vec4(in_p1, 1.0);
    vec2 s0 = c0.xy / c0.w * 0.5 * u_viewport;
    vec2 s1 = c1.xy / c1.w * 0.5 * u_viewport;
    vec2 d = s1 - s0;
    float len = length(d);
    vec2 dir = len > 1e-3 ? d / len : vec2(0.0, -1.0);
    vec2 perp = vec2(-dir.y, dir.x);
    float depth = mix(c0.w, c1.w, in_corner.x);
    // the drop's width in pixels, widened by defocus: the lens is focused far away, so near drops blur
    float true_w = in_diameter * u_focal / depth + 2.2 / depth;
    float width = max(true_w, 1.0);
    // blurred drops spread the same light over more pixels; distant drops fade into the veil
    v_alpha = in_bright * clamp(1.6 / width, 0.3, 1.0) * clamp(1.3 - depth / 24.0, 0.0, 1.0);
    vec4 c = mix(c0, c1, in_corner.x);
    vec2 px = (in_corner.x - 0.5) * 2.0 * dir * 0.8 + perp * in_corner.y * (width * 0.5 + 0.8);
    c.xy += px / (0.5 * u_viewport) * c.w;
    gl_Position = c;
    v_across = in_corner.y * (width * 0.5 + 0.8) / (width * 0.5);
    v_along = in_corner.x;
}
"""

RAIN_FS = """
#version 330
uniform vec3 u_tint;
in float v_across; in float v_alpha; in float v_along;
out vec4 frag;
void main() {
    float profile = exp(-1.2 * v_across * v_across);
    float ends = smoothstep(0.0, 0.15, v_along) * smoothstep(1.0, 0.85, v_along);
    frag = vec4(u_tint, v_alpha * profile * (0.35 + 0.65 * ends));
}
"""

SHADOW_VS = """
#version 330
uniform mat4 u_light_vp;
uniform vec3 u_offset;
in vec3 in_pos;
void main() { gl_Position = u_light_vp * vec4(in_pos + u_offset, 1.0); }
"""

SHADOW_FS = """
#version 330
void main() {}
"""
