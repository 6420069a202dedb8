#!/usr/bin/env python3
"""Optional cross-check of tools/stitch_oracle.py against real OpenGL.

Renders the fixtures of tests/fixtures/stitch/ with an OpenGL 4.5 compatibility context (Mesa's
llvmpipe through EGL, no display needed), the reference's own two GLSL shaders (read from a
checkout of BenTzuHsien/SpotStack; not copied here) and the reference's GL call sequence
(image/stitching_camera.py, image/utils/image_inside_opengl.py), and prints the difference to the
oracle's stitched.png. It checks the conventions the oracle states (texture origin, GL_REPEAT,
the read-back flip, the unset backColor, the clear colour) on a real rasteriser.

    python -m venv /tmp/glvenv && /tmp/glvenv/bin/pip install PyOpenGL numpy pillow
    EGL_PLATFORM=surfaceless /tmp/glvenv/bin/python tools/stitch_gl_check.py --shaders SPOTSTACK/image/assets

Measured (Mesa 22.3.6 llvmpipe): max |diff| 1 grey level on both cases; llvmpipe quantises
bilinear weights and computes in float32, the oracle does neither.
"""
import argparse
import os, sys, json, ctypes
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
import numpy as np
from PIL import Image
from OpenGL import EGL
from OpenGL.GL import *
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import stitch_oracle as so

def egl_context(w, h):
    dpy = EGL.eglGetDisplay(EGL.EGL_DEFAULT_DISPLAY)
    major, minor = EGL.EGLint(), EGL.EGLint()
    assert EGL.eglInitialize(dpy, ctypes.pointer(major), ctypes.pointer(minor))
    attrs = (EGL.EGLint * 13)(EGL.EGL_SURFACE_TYPE, EGL.EGL_PBUFFER_BIT, EGL.EGL_RED_SIZE, 8, EGL.EGL_GREEN_SIZE, 8,
        EGL.EGL_BLUE_SIZE, 8, EGL.EGL_RENDERABLE_TYPE, EGL.EGL_OPENGL_BIT, EGL.EGL_NONE, 0, 0)
    cfg = EGL.EGLConfig(); n = EGL.EGLint()
    assert EGL.eglChooseConfig(dpy, attrs, ctypes.pointer(cfg), 1, ctypes.pointer(n)) and n.value > 0
    surf = EGL.eglCreatePbufferSurface(dpy, cfg, (EGL.EGLint * 5)(EGL.EGL_WIDTH, w, EGL.EGL_HEIGHT, h, EGL.EGL_NONE))
    EGL.eglBindAPI(EGL.EGL_OPENGL_API)
    ctx = EGL.eglCreateContext(dpy, cfg, EGL.EGL_NO_CONTEXT, None)
    assert EGL.eglMakeCurrent(dpy, surf, surf, ctx)

def perspective(fovy, aspect, near, far):  # Mesa GLU gluPerspective
    r = fovy / 2 * np.pi / 180; cot = np.cos(r) / np.sin(r); dz = far - near
    m = np.zeros((4, 4)); m[0, 0] = cot / aspect; m[1, 1] = cot
    m[2, 2] = -(far + near) / dz; m[2, 3] = -2 * near * far / dz; m[3, 2] = -1
    return m

def look_at(eye, center, up):  # Mesa GLU gluLookAt
    f = center - eye; f /= np.linalg.norm(f)
    s = np.cross(f, up); s /= np.linalg.norm(s); u = np.cross(s, f)
    m = np.eye(4); m[0, :3] = s; m[1, :3] = u; m[2, :3] = -f
    t = np.eye(4); t[:3, 3] = -eye
    return m @ t

def texture(arr):
    tid = glGenTextures(1); glBindTexture(GL_TEXTURE_2D, tid)
    if arr.ndim == 3:
        glTexImage2D(GL_TEXTURE_2D, 0, GL_RGBA, arr.shape[1], arr.shape[0], 0, GL_RGB, GL_UNSIGNED_BYTE, arr)
    else:
        glTexImage2D(GL_TEXTURE_2D, 0, GL_RGBA, arr.shape[1], arr.shape[0], 0, GL_LUMINANCE, GL_UNSIGNED_BYTE, arr)
    glTexParameter(GL_TEXTURE_2D, GL_TEXTURE_MIN_FILTER, GL_LINEAR)
    glTexParameter(GL_TEXTURE_2D, GL_TEXTURE_MAG_FILTER, GL_LINEAR)
    glBindTexture(GL_TEXTURE_2D, 0)
    return tid

def render(d, w, h, shader_dir):
    left = json.load(open(os.path.join(d, "frontleft_fisheye_image.json")))
    right = json.load(open(os.path.join(d, "frontright_fisheye_image.json")))
    li = np.ascontiguousarray(np.asarray(Image.open(os.path.join(d, left["image"]))))
    ri = np.ascontiguousarray(np.asarray(Image.open(os.path.join(d, right["image"]))))
    fbo = glGenFramebuffers(1); glBindFramebuffer(GL_FRAMEBUFFER, fbo)
    rb = glGenRenderbuffers(1); glBindRenderbuffer(GL_RENDERBUFFER, rb)
    glRenderbufferStorage(GL_RENDERBUFFER, GL_RGBA8, w, h)
    glFramebufferRenderbuffer(GL_FRAMEBUFFER, GL_COLOR_ATTACHMENT0, GL_RENDERBUFFER, rb)
    glViewport(0, 0, w, h)
    from OpenGL.GL import shaders
    prog = shaders.compileProgram(shaders.compileShader(open(os.path.join(shader_dir, "shader_vert.glsl")).read(), GL_VERTEX_SHADER),
                                  shaders.compileShader(open(os.path.join(shader_dir, "shader_frag.glsl")).read(), GL_FRAGMENT_SHADER))
    t1, t2 = texture(ri), texture(li)
    # virtual camera, as in stitching_camera.py (pose algebra from the oracle)
    pr, pl = so.pose_from_json(right["body_T_image_sensor"]), so.pose_from_json(left["body_T_image_sensor"])
    eye_b = pr[0] + pl[0]; n_b = so.q_rotate(pr[1], [0, 0, 1]) + so.q_rotate(pl[1], [0, 0, 1])
    eye_b[1] = 0; n_b[1] = 0; n_b = n_b / np.linalg.norm(n_b)
    plane_b = eye_b + n_b * 2.0
    vo = so.se3_matrix(so.pose_from_json(right["vision_T_body"]))
    m3 = lambda v, w4=1: (vo @ np.append(v, w4))[:-1]
    plane_v, nrm_v, eye_v, up_v = m3(plane_b), m3(n_b, 0), m3(eye_b), m3(np.array([0, 0, 1.0]), 0)
    glClearColor(0, 0, 255, 0); glClear(GL_COLOR_BUFFER_BIT | GL_DEPTH_BUFFER_BIT)
    glMatrixMode(GL_PROJECTION); glLoadMatrixd(perspective(110, w / h, 0.1, 50.0).T)
    glUseProgram(prog)
    glActiveTexture(GL_TEXTURE0); glBindTexture(GL_TEXTURE_2D, t1); glUniform1i(glGetUniformLocation(prog, "image1"), 0)
    glActiveTexture(GL_TEXTURE1); glBindTexture(GL_TEXTURE_2D, t2); glUniform1i(glGetUniformLocation(prog, "image2"), 1)
    glUniformMatrix4fv(glGetUniformLocation(prog, "camera1_MVP"), 1, GL_TRUE, so.camera_mvp(right).astype(np.float32))
    glUniformMatrix4fv(glGetUniformLocation(prog, "camera2_MVP"), 1, GL_TRUE, so.camera_mvp(left).astype(np.float32))
    glMatrixMode(GL_MODELVIEW); glLoadMatrixd(look_at(eye_v, plane_v, up_v).T)
    lft = np.cross([0, 0, 1.0], nrm_v); lft /= np.linalg.norm(lft); upq = np.cross(nrm_v, lft); upq /= np.linalg.norm(upq)
    upq, lft = upq * 7, lft * 7
    vs = (plane_v + lft - upq, plane_v + lft + upq, plane_v - lft + upq, plane_v - lft - upq)
    glBegin(GL_TRIANGLES)
    for i in (0, 1, 2, 0, 2, 3): glVertex3fv(np.asarray(vs[i], dtype=np.float32))
    glEnd(); glFinish()
    glPixelStorei(GL_PACK_ALIGNMENT, 1)
    px = glReadPixels(0, 0, w, h, GL_RGB, GL_UNSIGNED_BYTE)
    return np.flipud(np.frombuffer(px, dtype=np.uint8).reshape(h, w, 3))

def main():
    ap = argparse.ArgumentParser(description="render the stitch fixtures with OpenGL and compare")
    ap.add_argument("--shaders", required=True, help="SpotStack's image/assets folder (shader_vert.glsl, shader_frag.glsl)")
    ap.add_argument("--fixtures", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests", "fixtures", "stitch"))
    ap.add_argument("--save", help="folder to write the GL renderings to")
    args = ap.parse_args()
    egl_context(1080, 720)
    print(glGetString(GL_RENDERER).decode(), glGetString(GL_VERSION).decode())
    worst = 0
    for name in ("spot_like", "mixed"):
        d = os.path.join(args.fixtures, name)
        want = np.asarray(Image.open(os.path.join(d, "stitched.png")))
        h, w = want.shape[:2]
        got = render(d, w, h, args.shaders)
        if args.save:
            Image.fromarray(got).save(os.path.join(args.save, f"{name}_gl.png"))
        diff = np.abs(got.astype(int) - want.astype(int))
        worst = max(worst, int(diff.max()))
        print(f"{name}: {w}x{h}: max |diff| {diff.max()}, mean {diff.mean():.3f}, values differing {int((diff > 0).sum())} of {diff.size}")
    sys.exit(0 if worst <= 1 else 1)


if __name__ == "__main__":
    main()
