#!/usr/bin/env python3
"""Oracle for lastmeter's Spot front-camera stitching (src/pipeline/stitch.rs).

An independent numpy re-statement of what the reference (BenTzuHsien/SpotStack,
commit e2d4f012359917a902b22e4ccc72803920629ece) renders with OpenGL when
`ImageFetcher(robot, use_front_stitching=True)` stitches the two front fisheye cameras. It
writes seeded, synthetic parity fixtures (camera models as JSON, images as PNG) under
tests/fixtures/stitch/, which tests/stitch.rs compares the Rust implementation against.

    /path/to/venv/bin/python tools/stitch_oracle.py [--out tests/fixtures/stitch] [--seed 0]

Only numpy and Pillow are needed. Re-running with the same seed rewrites the same files.

Facts taken from the reference (file:line at that commit; facts, not code)
--------------------------------------------------------------------------
Stitch output and virtual camera (image/stitching_camera.py):
 F1  :43-44   output is 1080 wide x 720 high (FRONT_IMAGE_WIDTH/HEIGHT); :54-56 the hidden
              pygame window, hence the default framebuffer and viewport, has that size.
 F2  :46      projection plane at RECT_STITCHING_DISTANCE_METERS = 2.0 m from the eye.
 F3  :92,112  stitch_images(front_right, front_left); update_images puts front_right in
              image1/camera1_MVP and front_left in image2/camera2_MVP
              (image/utils/compiled_shader.py:24-33).
 F4  :115     vo_T_body = front_right.vision_T_body.to_matrix() (only the RIGHT image's
              vision_T_body places the virtual camera; each camera's own MVP uses its own, F12).
 F5  :117-118 eye_wrt_body = right.position + left.position of body_T_image_sensor: the SUM,
              not the midpoint (so the eye sits at about twice the cameras' x and z).
 F6  :121-122 eye_norm_wrt_body = right.rot.transform_point(0,0,1) + left.rot.transform_point(0,0,1)
              (sum of the two optical axes, +z of each sensor frame, in body).
 F7  :125-126 the y components of both are set to 0 (virtual camera centred, looking level in y);
              :129 eye_norm normalised (ValueError when its norm is 0, :16-20).
 F8  :131-137 plane point = eye + 2.0 * eye_norm (body); plane point, eye (w=1) and normal (w=0)
              go to vision with vo_T_body; up = vo_T_body * (0,0,1,w=0), body +z.
 F9  :141-142 glClearColor(0, 0, 255, 0): colour components clamp to [0,1], so pixels the plane
              does not cover are (0, 0, 255) blue. (In practice none: F11.)
 F10 :145-147 gluPerspective(fovy=110 deg, aspect=1080/720 (Python 3 true division, 1.5),
              near 0.1, far 50); :166-170 gluLookAt(eye_wrt_vo, plane_wrt_vo, up_wrt_vo).
 F11 :65-90,172-173 the plane is a square quad of half-size 7 m centred on the plane point,
              normal eye_norm (in vision): left = normalize(cross((0,0,1) of VISION, n)),
              up = normalize(cross(n, left)); corners p +- 7 left +- 7 up, two triangles
              (0,1,2),(0,2,3). The view direction is n itself and the frustum at 2 m is
              +-2.856 m high, +-4.284 m wide (corner radius 5.15 m < 7 m), so the quad always
              fills the frame, at depth 2 m (inside near/far).
 F12 :178-185 glReadPixels(0,0,1080,720,GL_RGB,GL_UNSIGNED_BYTE) with PACK_ALIGNMENT 1, then
              numpy.flipud: output row 0 is the TOP of the window (window y = 719 - row).
              Output image columns go left to right along the lookAt side vector
              s = normalize(f x up); rows go down along -u, u = s x f. No rotation, no mirror.
 F13 :188     returned as a PIL Image (RGB, 1080x720), not resized here.
Per-camera model (image/utils/image_prepped_for_opengl.py):
 F14 :14-17   only FORMAT_JPEG is accepted; the image is numpy.asarray(PIL.Image.open(...)):
              H x W x 3 for RGB, H x W for greyscale (then uploaded as GL_LUMINANCE, F20).
 F15 :23-25   body_T_image_sensor = get_a_tform_b(snapshot, "body", frame_name_image_sensor);
              vision_T_body = get_vision_tform_body(snapshot): both from the response's own
              shot.transforms_snapshot.
 F16 :29-40   resolution = (source.cols, source.rows); focal_length = pinhole.intrinsics
              .focal_length.(x,y); principal_point = pinhole.intrinsics.principal_point.(x,y).
 F17 :44      sensor_T_vo = (vision_T_body * body_T_image_sensor).inverse() (bosdyn SE3Pose
              algebra: quaternion Hamilton product, inverse = conjugate, points rotated by
              q p q*, to_matrix with the 1 - 2(y^2 + z^2) form; none of it renormalises).
 F18 :46-52   MVP = K4 . sensor_T_vo.to_matrix(), K4 = identity 4x4 except K4[0,0] = fx/cols,
              K4[0,2] = cx/cols, K4[1,1] = fy/rows, K4[1,2] = cy/rows; so for a point in
              vision, with camera-frame (X,Y,Z): clip = (fx/cols X + cx/cols Z,
              fy/rows Y + cy/rows Z, Z, 1).
Textures (image/utils/image_inside_opengl.py):
 F19 :12-13   RGB images: glTexImage2D(internal GL_RGBA, W, H, GL_RGB, GL_UNSIGNED_BYTE); the
              first numpy row (image top) is texel row 0, i.e. texture t = 0; alpha = 1.
 F20 :15-16   greyscale: GL_LUMINANCE, so R = G = B = L.
 F21 :17-18   MIN and MAG filters GL_LINEAR (bilinear, no mipmaps). WRAP_S/WRAP_T are never set:
              the GL default GL_REPEAT applies, so within half a texel of an edge the bilinear
              tap wraps to the opposite edge. Texel (i, j) centre is at ((i+0.5)/W, (j+0.5)/H).
              UNPACK_ALIGNMENT is never set (default 4): rows of W*3 (W for grey) bytes are read
              correctly only when that is a multiple of 4 (true for Spot's 640-wide images).
Shaders (image/assets/shader_vert.glsl, image/assets/shader_frag.glsl):
 F22 vert:9-16 gl_Vertex is the point in vision; varyings camera1_MVP*p and camera2_MVP*p are
              interpolated perspective-correctly, so a fragment sees exactly MVP_i * P for the
              point P of the plane on that pixel's centre ray.
 F23 frag:36-47 z <= 0 (behind the camera): weight 0; else location = clip.xy / clip.z, i.e.
              ((fx X/Z + cx)/cols, (fy Y/Z + cy)/rows), the pinhole pixel over the image size.
 F24 frag:21-33 score: n = 1 - |2 loc - 1| per axis; 0 if min(n) < 0 (outside [0,1]^2);
              else pow(mix(n.x n.y, 1, 0.001), 10) = pow(0.999 n.x n.y + 0.001, 10).
 F25 frag:50-79 both textures sampled at their locations (even where the weight is 0);
              total = w1 + w2; total == 0 -> backColor, else sum(colour_i * (w_i / total)).
 F26 frag:4   uniform backColor is never set by the Python code, so it is vec4(0): BLACK
              (0,0,0) where the plane is drawn but neither camera sees it.
 F27          fragment colours are written to the 8-bit framebuffer as round(clamp(c)*255).
Pipeline around it (image/image_fetcher.py):
 F28 :28-41   ROTATION_ANGLE back 0, frontleft -78, frontright -102, left 0, right 180;
              SOURCE_NUMBER frontleft 0, frontright 1, left 2, back 3, right 4.
 F29 :63      every source requested with quality_percent=100, pixel_format RGB_U8 by default.
 F30 :199-214 get_four_images: front images go unrotated to ImagePreppedForOpenGL (the -78/-102
              rotations are only for the five-image path); others are decoded with PIL and
              .rotate(ROTATION_ANGLE) (:96-97; PIL's 0 and 180 degree fast paths: a copy and an
              exact 180 degree flip), then data_transform, stored at SOURCE_NUMBER - 1; the stitched
              image goes to index 0. Order: [front stitched, left, back, right(rotated 180)].
 F31 :214     the stitched image is stored WITHOUT data_transform (a PIL image), unlike the three
              others (:212 via _decrypt_image); with a tensor transform torch.stack (:216-217) would
              then fail, so a caller must transform it afterwards (the resize then happens there).
GPU-side caveats (why the Rust test tolerates 1 grey level): the reference computes in float32
and real GPUs (and Mesa) quantise bilinear weights to 8 bits; this oracle and lastmeter use float64
and exact weights, so they agree with each other to rounding ties, and with a given GPU to about
one grey level at high-contrast edges. tools/stitch_gl_check.py renders the same fixtures with
real OpenGL (Mesa llvmpipe) and the reference's own shaders: max |diff| 1 grey level to this oracle.
"""

import argparse
import json
import os

import numpy as np
from PIL import Image

# Constants of the reference (see the facts above).
OUT_W, OUT_H = 1080, 720  # F1
PLANE_DISTANCE = 2.0  # F2
FOVY_DEG = 110.0  # F10
Z_NEAR, Z_FAR = 0.1, 50.0  # F10
QUAD_HALF = 7.0  # F11
CLEAR_RGB = (0, 0, 255)  # F9
BACK_RGB = (0, 0, 0)  # F26
BLEND_MIN, BLEND_POW = 0.001, 10.0  # F24


# --- bosdyn math_helpers semantics (F17), written out on plain arrays -------------------------

def q_mul(a, b):
    """Hamilton product of quaternions (w, x, y, z)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ])


def q_conj(q):
    return np.array([q[0], -q[1], -q[2], -q[3]])


def q_rotate(q, p):
    """q * (0, p) * conj(q), as Quat.transform_point (no renormalisation)."""
    r = q_mul(q, q_mul(np.array([0.0, p[0], p[1], p[2]]), q_conj(q)))
    return r[1:]


def q_matrix(q):
    """Quat.to_matrix: the 1 - 2(..) form, valid for unit quaternions only."""
    w, x, y, z = q
    return np.array([
        [1 - 2 * y * y - 2 * z * z, 2 * x * y - 2 * z * w, 2 * x * z + 2 * y * w],
        [2 * x * y + 2 * z * w, 1 - 2 * x * x - 2 * z * z, 2 * y * z - 2 * x * w],
        [2 * x * z - 2 * y * w, 2 * y * z + 2 * x * w, 1 - 2 * x * x - 2 * y * y],
    ])


def se3_mul(a, b):
    """a * b for poses (position, quaternion)."""
    return (a[0] + q_rotate(a[1], b[0]), q_mul(a[1], b[1]))


def se3_inverse(a):
    qi = q_conj(a[1])
    return (-q_rotate(qi, a[0]), qi)


def se3_matrix(a):
    m = np.eye(4)
    m[:3, :3] = q_matrix(a[1])
    m[:3, 3] = a[0]
    return m


def pose_from_json(p):
    pos = np.array([p["position"][k] for k in "xyz"], dtype=np.float64)
    rot = np.array([p["rotation"][k] for k in "wxyz"], dtype=np.float64)
    return (pos, rot)


def normalize(v):
    n = np.linalg.norm(v)
    if n == 0:
        raise ValueError("zero vector")
    return v / n


# --- the render ------------------------------------------------------------------------------

def camera_mvp(cam):
    """F16-F18: the 4x4 matrix from vision to (u/cols, v/rows)-homogeneous coordinates."""
    k = np.eye(4)
    i = cam["intrinsics"]
    k[0, 0] = i["fx"] / cam["width"]
    k[0, 2] = i["cx"] / cam["width"]
    k[1, 1] = i["fy"] / cam["height"]
    k[1, 2] = i["cy"] / cam["height"]
    sensor_t_vo = se3_inverse(se3_mul(pose_from_json(cam["vision_T_body"]), pose_from_json(cam["body_T_image_sensor"])))
    return k @ se3_matrix(sensor_t_vo)


def texture_rgb(img):
    """F19-F20: texel values in [0,1], H x W x 3 (grey replicated)."""
    a = np.asarray(img)
    if a.ndim == 2:
        a = np.repeat(a[:, :, None], 3, axis=2)
    return a.astype(np.float64) / 255.0


def sample_linear_repeat(tex, s, t):
    """F21: GL_LINEAR with GL_REPEAT at normalised coordinates (s, t) (arrays)."""
    h, w, _ = tex.shape
    x = s * w - 0.5
    y = t * h - 0.5
    x0 = np.floor(x)
    y0 = np.floor(y)
    ax = (x - x0)[..., None]
    ay = (y - y0)[..., None]
    x0 = x0.astype(np.int64)
    y0 = y0.astype(np.int64)
    xa, xb = np.mod(x0, w), np.mod(x0 + 1, w)
    ya, yb = np.mod(y0, h), np.mod(y0 + 1, h)
    top = tex[ya, xa] * (1 - ax) + tex[ya, xb] * ax
    bot = tex[yb, xa] * (1 - ax) + tex[yb, xb] * ax
    return top * (1 - ay) + bot * ay


def blend_score(loc):
    """F24 on an (..., 2) array of locations."""
    n = 1.0 - np.abs(loc * 2.0 - 1.0)
    inside = np.minimum(n[..., 0], n[..., 1]) >= 0.0
    score = (n[..., 0] * n[..., 1]) * (1.0 - BLEND_MIN) + BLEND_MIN
    return np.where(inside, score ** BLEND_POW, 0.0)


def project(mvp, points):
    """F22-F23: weight and location of each vision point (N x 3) in one camera."""
    q = points @ mvp[:, :3].T + mvp[:, 3]
    front = q[:, 2] > 0.0
    z = np.where(front, q[:, 2], 1.0)
    loc = q[:, :2] / z[:, None]
    loc = np.where(front[:, None], loc, 0.0)
    w = np.where(front, blend_score(loc), 0.0)
    return w, loc


def stitch(right, right_img, left, left_img, out_w=OUT_W, out_h=OUT_H):
    """The reference's stitch_images(front_right, front_left) as a uint8 H x W x 3 array."""
    pr_r, pr_l = pose_from_json(right["body_T_image_sensor"]), pose_from_json(left["body_T_image_sensor"])
    eye_b = pr_r[0] + pr_l[0]  # F5
    axis_b = q_rotate(pr_r[1], [0.0, 0.0, 1.0]) + q_rotate(pr_l[1], [0.0, 0.0, 1.0])  # F6
    eye_b[1] = 0.0  # F7
    axis_b[1] = 0.0
    axis_b = normalize(axis_b)
    plane_b = eye_b + axis_b * PLANE_DISTANCE  # F8
    vo_t_body = se3_matrix(pose_from_json(right["vision_T_body"]))  # F4
    rot, trans = vo_t_body[:3, :3], vo_t_body[:3, 3]
    plane_v = rot @ plane_b + trans
    normal_v = rot @ axis_b
    eye_v = rot @ eye_b + trans
    up_v = rot @ np.array([0.0, 0.0, 1.0])

    # gluLookAt / gluPerspective (F10): forward f, side s, up u; a pixel centre's ray.
    f = normalize(plane_v - eye_v)
    s = normalize(np.cross(f, up_v))
    u = np.cross(s, f)
    cot = 1.0 / np.tan(np.radians(FOVY_DEG) / 2.0)
    aspect = out_w / out_h
    cols = (2.0 * np.arange(out_w) + 1.0) / out_w - 1.0  # NDC x of pixel centres
    rows = 1.0 - (2.0 * np.arange(out_h) + 1.0) / out_h  # NDC y; output row 0 is the top (F12)
    gx = cols * (aspect / cot)
    gy = rows / cot
    d = f[None, None, :] + gx[None, :, None] * s[None, None, :] + gy[:, None, None] * u[None, None, :]
    d = d.reshape(-1, 3)
    # Ray-plane intersection (F11); the view depth along f is t * (d . f) = t since d . f = 1.
    t = np.dot(plane_v - eye_v, normal_v) / (d @ normal_v)
    p = eye_v[None, :] + t[:, None] * d
    left_q = normalize(np.cross(np.array([0.0, 0.0, 1.0]), normal_v))
    up_q = normalize(np.cross(normal_v, left_q))
    rel = p - plane_v
    depth = t * (d @ f)
    covered = (np.abs(rel @ left_q) <= QUAD_HALF) & (np.abs(rel @ up_q) <= QUAD_HALF) & (depth >= Z_NEAR) & (depth <= Z_FAR)

    w1, loc1 = project(camera_mvp(right), p)  # image1 = front_right (F3)
    w2, loc2 = project(camera_mvp(left), p)  # image2 = front_left
    c1 = sample_linear_repeat(texture_rgb(right_img), loc1[:, 0], loc1[:, 1])
    c2 = sample_linear_repeat(texture_rgb(left_img), loc2[:, 0], loc2[:, 1])
    total = w1 + w2
    safe = np.where(total == 0.0, 1.0, total)
    colour = c1 * (w1 / safe)[:, None] + c2 * (w2 / safe)[:, None]  # F25
    out = np.floor(np.clip(colour, 0.0, 1.0) * 255.0 + 0.5)  # F27
    out = np.where((total == 0.0)[:, None], np.array(BACK_RGB, dtype=np.float64), out)  # F26
    out = np.where(covered[:, None], out, np.array(CLEAR_RGB, dtype=np.float64))  # F9
    return out.reshape(out_h, out_w, 3).astype(np.uint8)


# --- synthetic cameras and images ------------------------------------------------------------

def quat_from_matrix(m):
    """A unit quaternion (w, x, y, z) of a rotation matrix (w >= 0)."""
    tr = np.trace(m)
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = np.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k]) * 2
        q = [0.0] * 4
        q[0] = (m[k, j] - m[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (m[j, i] + m[i, j]) / s
        q[1 + k] = (m[k, i] + m[i, k]) / s
    q = np.array(q)
    return q if q[0] >= 0 else -q


def rot_axis(axis, deg):
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


# Sensor frame (x right, y down, z optical axis) in body (x forward, y left, z up) for a camera
# looking straight ahead, upright.
SENSOR_IN_BODY = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def sensor_rotation(yaw, pitch_down, roll):
    """body_R_sensor: yaw about body z (+ = to the left), pitch down about body y, then a roll about
    the optical axis (Spot's front cameras are mounted about 90 degrees rolled)."""
    return rot_axis("z", yaw) @ rot_axis("y", pitch_down) @ SENSOR_IN_BODY @ rot_axis("z", roll)


def pose_json(pos, quat):
    return {"position": dict(zip("xyz", map(float, pos))), "rotation": dict(zip("wxyz", map(float, quat)))}


def camera_json(name, image_file, w, h, fx, fy, cx, cy, body_t_sensor, vision_t_body):
    return {
        "name": name,
        "image": image_file,
        "width": w,
        "height": h,
        "intrinsics": {"fx": fx, "fy": fy, "cx": cx, "cy": cy},
        "body_T_image_sensor": body_t_sensor,
        "vision_T_body": vision_t_body,
    }


def synthetic_image(rng, w, h, cell, grey=False):
    """Random-coloured square cells (bilinear sampling errors of a fraction of a texel show at
    every cell edge), distinct 1-px border colours on all four sides (GL_REPEAT wrap shows), and
    a smooth gradient (sub-texel offsets show everywhere). Piecewise smooth, so PNG stays small."""
    ch = 1 if grey else 3
    cells = rng.integers(0, 256, size=((h + cell - 1) // cell, (w + cell - 1) // cell, ch))
    img = np.repeat(np.repeat(cells, cell, axis=0), cell, axis=1)[:h, :w].astype(np.float64)
    yy, xx = np.mgrid[0:h, 0:w]
    img = 0.6 * img + 0.4 * (255.0 * (0.5 + 0.5 * np.sin(xx / 23.0 + yy / 37.0)))[:, :, None]
    img[0, :] = 255.0
    img[-1, :] = 0.0
    img[:, 0] = 200.0 if grey else [255.0, 0.0, 0.0]
    img[:, -1] = 60.0 if grey else [0.0, 255.0, 0.0]
    img = np.clip(np.round(img), 0, 255).astype(np.uint8)
    return Image.fromarray(img[:, :, 0] if grey else img, "L" if grey else "RGB")


def vision_t_body(pos, yaw, pitch, roll):
    r = rot_axis("z", yaw) @ rot_axis("y", pitch) @ rot_axis("x", roll)
    return pose_json(pos, quat_from_matrix(r))


def cases(rng):
    """(name, output size, left camera, left image, right camera, right image)."""
    out = []
    # 1. Spot-like: 640 x 480 fisheye pinholes, crossed front cameras (the left-mounted one looks
    #    right), pitched down, rolled about +-90; one vision_T_body for both; full output size.
    vtb = vision_t_body([3.2, -1.5, 0.45], 37.0, 2.0, -1.0)
    for name, size in (("spot_like", (OUT_W, OUT_H)),):
        lr = sensor_rotation(-33.0, 24.0, -78.0)
        rr = sensor_rotation(33.0, 24.0, -102.0)
        left = camera_json("frontleft_fisheye_image", "frontleft.png", 640, 480, 330.1, 329.6, 318.7, 241.3,
                           pose_json([0.415, 0.037, -0.023], quat_from_matrix(lr)), vtb)
        right = camera_json("frontright_fisheye_image", "frontright.png", 640, 480, 331.4, 330.9, 322.2, 238.5,
                            pose_json([0.415, -0.037, -0.023], quat_from_matrix(rr)), vtb)
        out.append((name, size, left, synthetic_image(rng, 640, 480, 16), right, synthetic_image(rng, 640, 480, 16)))
    # 2. Mixed: different sizes and intrinsics, a greyscale left image, the two responses with
    #    different vision_T_body (taken at different times), a tilted body, a slightly non-unit
    #    quaternion (the SDK's formulas do not renormalise), wide yaw so that parts of the plane
    #    are behind a camera and parts seen by neither (black), at a smaller output size.
    lr = sensor_rotation(-55.0, 10.0, -85.0)
    rr = sensor_rotation(48.0, 30.0, -95.0)
    rq = quat_from_matrix(rr) * (1.0 + 4e-4)
    left = camera_json("frontleft_fisheye_image", "frontleft.png", 320, 240, 150.0, 162.0, 170.5, 110.25,
                       pose_json([0.40, 0.05, 0.01], quat_from_matrix(lr)), vision_t_body([0.0, 0.0, 0.5], -120.0, 6.0, 4.0))
    right = camera_json("frontright_fisheye_image", "frontright.png", 400, 300, 260.0, 255.0, 190.0, 160.0,
                        pose_json([0.43, -0.02, -0.04], rq), vision_t_body([0.02, -0.01, 0.49], -119.0, 5.5, 4.5))
    out.append(("mixed", (360, 240), left, synthetic_image(rng, 320, 240, 8, grey=True), right, synthetic_image(rng, 400, 300, 8)))
    return out


def views_case(rng, root):
    """F30: the three other views (left, back, right) and the expected rotations via PIL itself."""
    d = os.path.join(root, "views")
    os.makedirs(d, exist_ok=True)
    meta = {"sources": {}, "expected": []}
    for name, angle in (("left_fisheye_image", 0), ("back_fisheye_image", 0), ("right_fisheye_image", 180)):
        img = synthetic_image(rng, 64, 48, 4)
        img.save(os.path.join(d, f"{name}.png"))
        img.rotate(angle).save(os.path.join(d, f"{name}.expected.png"))
        meta["sources"][name] = {"file": f"{name}.png", "pil_rotate_degrees": angle}
    meta["expected"] = ["front (stitched)", "left_fisheye_image", "back_fisheye_image", "right_fisheye_image"]
    with open(os.path.join(d, "views.json"), "w") as f:
        json.dump(meta, f, indent=1)
        f.write("\n")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "..", "tests", "fixtures", "stitch"))
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    root = os.path.abspath(args.out)
    for name, (w, h), left, left_img, right, right_img in cases(rng):
        d = os.path.join(root, name)
        os.makedirs(d, exist_ok=True)
        left_img.save(os.path.join(d, left["image"]))
        right_img.save(os.path.join(d, right["image"]))
        # What the Rust side reads back, so the oracle works on the decoded PNGs too.
        li, ri = Image.open(os.path.join(d, left["image"])), Image.open(os.path.join(d, right["image"]))
        for cam, fname in ((left, "frontleft_fisheye_image.json"), (right, "frontright_fisheye_image.json")):
            with open(os.path.join(d, fname), "w") as f:
                json.dump(cam, f, indent=1)
                f.write("\n")
        out = stitch(right, ri, left, li, w, h)
        Image.fromarray(out, "RGB").save(os.path.join(d, "stitched.png"), optimize=True)
        with open(os.path.join(d, "case.json"), "w") as f:
            json.dump({"width": w, "height": h, "black": int((out == 0).all(axis=2).sum()),
                       "blue": int((out == np.array(CLEAR_RGB)).all(axis=2).sum())}, f)
            f.write("\n")
        print(f"{name}: {w}x{h}, black (no camera) pixels {int((out == 0).all(axis=2).sum())}")
    views_case(rng, root)


if __name__ == "__main__":
    main()
