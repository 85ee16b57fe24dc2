//! A CPU z-buffer rasterizer: depth (mm, along the optical axis), instance ids, object
//! coordinates (each object's own frame, mm), normals and Lambert-shaded vertex colours.
//!
//! Conventions: pixel `(x, y)` samples the ray through its centre, `u = x`, `v = y` in
//! [`Intrinsics`]' OpenCV convention; attributes are interpolated perspective-correctly
//! (barycentrics of `1/z`-weighted values). Triangles with a vertex closer than
//! [`RenderOptions::near`] are skipped (no near-plane clipping: objects sit well in front of
//! the camera).
//!
//! The raster pass writes only depth, the item, the triangle and two barycentrics per pixel;
//! attributes are resolved on demand, so depth-only users (hypothesis scoring) pay nothing for
//! them. A [`Renderer`] keeps its buffers and clears only the region the last render touched.

use nalgebra::{Point3, Vector3};

use crate::base::camera::Intrinsics;
use crate::base::mesh::Mesh;
use crate::base::pose::Pose;

pub mod lamps;
pub mod shade;
pub mod shadow;
pub use shade::{Light, Lighting, SurfacePoint};
pub use shadow::ShadowMap;

/// Default near distance (mm).
pub const DEFAULT_NEAR_MM: f64 = 10.0;
/// Default ambient share of the Lambert shading.
pub const DEFAULT_AMBIENT: f32 = 0.35;

/// A rectangle of pixels `[x0, x0 + width) × [y0, y0 + height)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Window {
    pub x0: u32,
    pub y0: u32,
    pub width: u32,
    pub height: u32,
}

impl Window {
    pub fn full(k: &Intrinsics) -> Self {
        Self {
            x0: 0,
            y0: 0,
            width: k.width,
            height: k.height,
        }
    }

    /// The box `[x0, x1) × [y0, y1)` clipped to the image; `None` if empty.
    pub fn clipped(x0: i64, y0: i64, x1: i64, y1: i64, k: &Intrinsics) -> Option<Self> {
        let (x0, y0) = (x0.max(0), y0.max(0));
        let (x1, y1) = (x1.min(k.width as i64), y1.min(k.height as i64));
        if x1 <= x0 || y1 <= y0 {
            return None;
        }
        Some(Self {
            x0: x0 as u32,
            y0: y0 as u32,
            width: (x1 - x0) as u32,
            height: (y1 - y0) as u32,
        })
    }

    #[inline]
    pub fn contains(&self, x: u32, y: u32) -> bool {
        x >= self.x0 && y >= self.y0 && x < self.x0 + self.width && y < self.y0 + self.height
    }

    pub fn area(&self) -> usize {
        self.width as usize * self.height as usize
    }
}

/// One mesh to draw under a pose.
#[derive(Debug, Clone, Copy)]
pub struct RenderItem<'a> {
    pub mesh: &'a Mesh,
    /// Model-to-camera pose.
    pub pose: Pose,
    /// Label written to the instance image (must be ≥ 1; 0 is background).
    pub label: u16,
}

/// Rasterizer settings.
#[derive(Debug, Clone, Copy)]
pub struct RenderOptions {
    /// Render only inside this window (default: the full image).
    pub window: Option<Window>,
    /// Skip triangles facing away from the camera (only for closed, outward-oriented meshes).
    pub cull_back_faces: bool,
    /// Triangles with a vertex nearer than this (mm) are skipped.
    pub near: f64,
}

impl Default for RenderOptions {
    fn default() -> Self {
        Self {
            window: None,
            cull_back_faces: false,
            near: DEFAULT_NEAR_MM,
        }
    }
}

/// Lambert shading settings.
#[derive(Debug, Clone, Copy)]
pub struct Shading {
    /// Direction from the surface towards the light, in camera coordinates.
    pub light_dir: Vector3<f64>,
    pub ambient: f32,
    /// Multiplies the shaded colour (light intensity).
    pub intensity: f32,
}

impl Default for Shading {
    fn default() -> Self {
        Self {
            light_dir: Vector3::new(-0.2, -0.6, -1.0).normalize(),
            ambient: DEFAULT_AMBIENT,
            intensity: 1.0,
        }
    }
}

/// Reusable rasterizer state.
#[derive(Debug, Default)]
pub struct Renderer {
    win: Option<Window>,
    depth: Vec<f32>,
    item: Vec<u16>,
    tri: Vec<u32>,
    bary: Vec<[f32; 2]>,
    /// Touched region of the last render, in window coordinates `[x0, x1) × [y0, y1)`.
    dirty: Option<(u32, u32, u32, u32)>,
    /// Screen position and 1/z of the current item's vertices (scratch).
    screen: Vec<[f64; 3]>,
    /// Items drawn by the last render: (label, pose).
    drawn: Vec<(u16, Pose)>,
}

/// Owned full-image render output.
#[derive(Debug, Clone)]
pub struct RenderOutput {
    pub width: u32,
    pub height: u32,
    /// Depth along the optical axis (mm), 0 where nothing was drawn.
    pub depth: Vec<f32>,
    /// Item label per pixel (0 = background).
    pub label: Vec<u16>,
    /// Object coordinates in the drawn object's frame (mm); zero on background.
    pub xyz: Vec<[f32; 3]>,
    /// Shaded colour (linear 0–1), black on background.
    pub color: Vec<[f32; 3]>,
}

impl RenderOutput {
    pub fn index(&self, x: u32, y: u32) -> usize {
        y as usize * self.width as usize + x as usize
    }

    /// Pixels labelled `label`.
    pub fn mask(&self, label: u16) -> Vec<bool> {
        self.label.iter().map(|&l| l == label).collect()
    }
}

impl Renderer {
    pub fn new() -> Self {
        Self::default()
    }

    fn prepare(&mut self, win: Window) {
        if self.win != Some(win) {
            let n = win.area();
            let same_size = self
                .win
                .map(|w| w.width == win.width && w.height == win.height)
                .unwrap_or(false);
            if !same_size {
                self.depth.clear();
                self.depth.resize(n, 0.0);
                self.item.clear();
                self.item.resize(n, 0);
                self.tri.resize(n, 0);
                self.bary.resize(n, [0.0; 2]);
                self.dirty = None;
            }
            self.win = Some(win);
        }
        if let Some((x0, y0, x1, y1)) = self.dirty.take() {
            let w = win.width as usize;
            for y in y0..y1 {
                let row = y as usize * w;
                self.depth[row + x0 as usize..row + x1 as usize].fill(0.0);
                self.item[row + x0 as usize..row + x1 as usize].fill(0);
            }
        }
    }

    /// Rasterizes `items` (z-buffered against each other). Query the result with the
    /// accessors or [`Renderer::output`].
    pub fn render(&mut self, items: &[RenderItem], k: &Intrinsics, opts: &RenderOptions) {
        let win = opts.window.unwrap_or_else(|| Window::full(k));
        self.prepare(win);
        self.drawn.clear();
        let w = win.width as usize;
        let (wx0, wy0) = (win.x0 as f64, win.y0 as f64);
        let (wx1, wy1) = (
            (win.x0 + win.width) as f64 - 1.0,
            (win.y0 + win.height) as f64 - 1.0,
        );
        let (mut dx0, mut dy0, mut dx1, mut dy1) = (u32::MAX, u32::MAX, 0u32, 0u32);
        for (ii, it) in items.iter().enumerate() {
            self.drawn.push((it.label, it.pose));
            let m = it.pose.to_homogeneous();
            self.screen.clear();
            for v in &it.mesh.vertices {
                let x = m[(0, 0)] * v.x + m[(0, 1)] * v.y + m[(0, 2)] * v.z + m[(0, 3)];
                let y = m[(1, 0)] * v.x + m[(1, 1)] * v.y + m[(1, 2)] * v.z + m[(1, 3)];
                let z = m[(2, 0)] * v.x + m[(2, 1)] * v.y + m[(2, 2)] * v.z + m[(2, 3)];
                if z < opts.near {
                    self.screen.push([0.0, 0.0, -1.0]);
                } else {
                    let iz = 1.0 / z;
                    self.screen
                        .push([k.fx * x * iz + k.cx, k.fy * y * iz + k.cy, iz]);
                }
            }
            let item_id = (ii + 1) as u16;
            for (fi, f) in it.mesh.faces.iter().enumerate() {
                let a = self.screen[f[0] as usize];
                let b = self.screen[f[1] as usize];
                let c = self.screen[f[2] as usize];
                if a[2] < 0.0 || b[2] < 0.0 || c[2] < 0.0 {
                    continue;
                }
                let area = (b[0] - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (b[1] - a[1]);
                if area.abs() < 1e-12 || (opts.cull_back_faces && area > 0.0) {
                    continue;
                }
                let minx = fast_ceil(a[0].min(b[0]).min(c[0])).max(wx0);
                let maxx = fast_floor(a[0].max(b[0]).max(c[0])).min(wx1);
                let miny = fast_ceil(a[1].min(b[1]).min(c[1])).max(wy0);
                let maxy = fast_floor(a[1].max(b[1]).max(c[1])).min(wy1);
                if minx > maxx || miny > maxy {
                    continue;
                }
                let inv_area = 1.0 / area;
                // Edge functions scaled by 1/area: e_i(p) = barycentric of vertex i.
                let e0 = edge_coeffs(&b, &c, inv_area);
                let e1 = edge_coeffs(&c, &a, inv_area);
                let e2 = edge_coeffs(&a, &b, inv_area);
                let (ix0, ix1) = (minx as u32, maxx as u32);
                let (iy0, iy1) = (miny as u32, maxy as u32);
                let mut touched = false;
                for py in iy0..=iy1 {
                    let fy = py as f64;
                    let row = (py - win.y0) as usize * w;
                    let fx = ix0 as f64;
                    let mut l0 = e0[0] * fx + e0[1] * fy + e0[2];
                    let mut l1 = e1[0] * fx + e1[1] * fy + e1[2];
                    let mut l2 = e2[0] * fx + e2[1] * fy + e2[2];
                    for px in ix0..=ix1 {
                        if l0 >= 0.0 && l1 >= 0.0 && l2 >= 0.0 {
                            let invz = l0 * a[2] + l1 * b[2] + l2 * c[2];
                            let z = (1.0 / invz) as f32;
                            let idx = row + (px - win.x0) as usize;
                            let d = self.depth[idx];
                            if d == 0.0 || z < d {
                                self.depth[idx] = z;
                                self.item[idx] = item_id;
                                self.tri[idx] = fi as u32;
                                let s = 1.0 / invz;
                                self.bary[idx] = [(l1 * b[2] * s) as f32, (l2 * c[2] * s) as f32];
                                touched = true;
                            }
                        }
                        l0 += e0[0];
                        l1 += e1[0];
                        l2 += e2[0];
                    }
                }
                if touched {
                    dx0 = dx0.min(ix0 - win.x0);
                    dx1 = dx1.max(ix1 - win.x0 + 1);
                    dy0 = dy0.min(iy0 - win.y0);
                    dy1 = dy1.max(iy1 - win.y0 + 1);
                }
            }
        }
        if dx0 < dx1 {
            self.dirty = Some((dx0, dy0, dx1, dy1));
        }
    }

    /// Renders one object model alone under `pose` over the full image, culling back faces
    /// when the mesh allows it; returns the item to pass to the attribute accessors.
    pub fn render_model<'m>(
        &mut self,
        model: &'m crate::base::object::ObjectModel,
        pose: &Pose,
        k: &Intrinsics,
    ) -> [RenderItem<'m>; 1] {
        let item = [RenderItem {
            mesh: &model.mesh,
            pose: *pose,
            label: 1,
        }];
        self.render(
            &item,
            k,
            &RenderOptions {
                cull_back_faces: model.cullable,
                ..Default::default()
            },
        );
        item
    }

    /// The window of the last render.
    pub fn window(&self) -> Option<Window> {
        self.win
    }

    /// Bounding rectangle `[x0, x1) × [y0, y1)` (absolute pixels) of what the last render
    /// may have touched, `None` if nothing was drawn.
    pub fn touched(&self) -> Option<(u32, u32, u32, u32)> {
        let w = self.win?;
        self.dirty
            .map(|(a, b, c, d)| (a + w.x0, b + w.y0, c + w.x0, d + w.y0))
    }

    #[inline]
    fn local(&self, x: u32, y: u32) -> Option<usize> {
        let w = self.win?;
        if !w.contains(x, y) {
            return None;
        }
        Some((y - w.y0) as usize * w.width as usize + (x - w.x0) as usize)
    }

    /// Depth (mm) at absolute pixel `(x, y)`; 0 where nothing was drawn or outside the window.
    #[inline]
    pub fn depth(&self, x: u32, y: u32) -> f32 {
        self.local(x, y).map(|i| self.depth[i]).unwrap_or(0.0)
    }

    /// Label of the item drawn at `(x, y)` (0 = none).
    #[inline]
    pub fn label(&self, x: u32, y: u32) -> u16 {
        match self.local(x, y) {
            Some(i) if self.item[i] > 0 => self.drawn[self.item[i] as usize - 1].0,
            _ => 0,
        }
    }

    /// Index (into the rendered items) of the item drawn at `(x, y)`.
    #[inline]
    pub fn item_index(&self, x: u32, y: u32) -> Option<usize> {
        match self.local(x, y) {
            Some(i) if self.item[i] > 0 => Some(self.item[i] as usize - 1),
            _ => None,
        }
    }

    fn surface(&self, items: &[RenderItem], x: u32, y: u32) -> Option<(usize, [u32; 3], [f64; 3])> {
        let i = self.local(x, y)?;
        if self.item[i] == 0 {
            return None;
        }
        let ii = self.item[i] as usize - 1;
        let f = items.get(ii)?.mesh.faces[self.tri[i] as usize];
        let [b1, b2] = self.bary[i];
        Some((ii, f, [1.0 - b1 as f64 - b2 as f64, b1 as f64, b2 as f64]))
    }

    /// Everything shading needs at `(x, y)`: the item index, the interpolated vertex colour
    /// (albedo, linear 0–1), the unit normal and the position in the *camera* frame (mm).
    pub fn surface_point(
        &self,
        items: &[RenderItem],
        k: &Intrinsics,
        x: u32,
        y: u32,
    ) -> Option<SurfacePoint> {
        let (ii, f, b) = self.surface(items, x, y)?;
        let mesh = items[ii].mesh;
        let mut albedo = [0.0f32; 3];
        for (kk, &vi) in f.iter().enumerate() {
            for (c, a) in albedo.iter_mut().enumerate() {
                *a += mesh.colors[vi as usize][c] * b[kk] as f32;
            }
        }
        let n = &mesh.normals;
        let normal = (n[f[0] as usize] * b[0] + n[f[1] as usize] * b[1] + n[f[2] as usize] * b[2])
            .try_normalize(1e-12)
            .map(|n| items[ii].pose.rotation * n)
            .unwrap_or_else(Vector3::zeros);
        let z = self.depth(x, y) as f64;
        let position = Point3::from(k.ray(x as f64, y as f64) * z);
        Some(SurfacePoint {
            item: ii,
            albedo,
            normal,
            position,
        })
    }

    /// Object coordinates (model frame, mm) of the surface at `(x, y)`. `items` must be the
    /// slice passed to the last [`Renderer::render`].
    pub fn xyz(&self, items: &[RenderItem], x: u32, y: u32) -> Option<Point3<f64>> {
        let (ii, f, b) = self.surface(items, x, y)?;
        let v = &items[ii].mesh.vertices;
        Some(Point3::from(
            v[f[0] as usize].coords * b[0]
                + v[f[1] as usize].coords * b[1]
                + v[f[2] as usize].coords * b[2],
        ))
    }

    /// Interpolated unit normal in the *model* frame at `(x, y)`.
    pub fn normal(&self, items: &[RenderItem], x: u32, y: u32) -> Option<Vector3<f64>> {
        let (ii, f, b) = self.surface(items, x, y)?;
        let n = &items[ii].mesh.normals;
        (n[f[0] as usize] * b[0] + n[f[1] as usize] * b[1] + n[f[2] as usize] * b[2])
            .try_normalize(1e-12)
    }

    /// Lambert-shaded vertex colour at `(x, y)` (linear, 0–1).
    pub fn color(
        &self,
        items: &[RenderItem],
        x: u32,
        y: u32,
        shading: &Shading,
    ) -> Option<[f32; 3]> {
        let (ii, f, b) = self.surface(items, x, y)?;
        let mesh = items[ii].mesh;
        let mut alb = [0.0f32; 3];
        for (k, &vi) in f.iter().enumerate() {
            for (c, a) in alb.iter_mut().enumerate() {
                *a += mesh.colors[vi as usize][c] * b[k] as f32;
            }
        }
        let n = self
            .normal(items, x, y)
            .map(|n| items[ii].pose.rotation * n)
            .unwrap_or_else(Vector3::zeros);
        let diffuse = (n.dot(&shading.light_dir).max(0.0)) as f32;
        let s = (shading.ambient + (1.0 - shading.ambient) * diffuse) * shading.intensity;
        Some(alb.map(|a| (a * s).clamp(0.0, 1.0)))
    }

    /// Full-image owned output of the last render (attributes resolved in the touched region).
    pub fn output(&self, items: &[RenderItem], k: &Intrinsics, shading: &Shading) -> RenderOutput {
        let (w, h) = (k.width, k.height);
        let n = (w * h) as usize;
        let mut out = RenderOutput {
            width: w,
            height: h,
            depth: vec![0.0; n],
            label: vec![0; n],
            xyz: vec![[0.0; 3]; n],
            color: vec![[0.0; 3]; n],
        };
        if let Some((x0, y0, x1, y1)) = self.touched() {
            for y in y0..y1.min(h) {
                for x in x0..x1.min(w) {
                    let d = self.depth(x, y);
                    if d == 0.0 {
                        continue;
                    }
                    let i = (y * w + x) as usize;
                    out.depth[i] = d;
                    out.label[i] = self.label(x, y);
                    if let Some(p) = self.xyz(items, x, y) {
                        out.xyz[i] = [p.x as f32, p.y as f32, p.z as f32];
                    }
                    if let Some(c) = self.color(items, x, y, shading) {
                        out.color[i] = c;
                    }
                }
            }
        }
        out
    }
}

/// `floor` without a libm call (x86-64's baseline has no rounding instruction); exact for
/// |x| < 2⁵³, which screen coordinates always are (huge values are clamped by the window).
#[inline(always)]
fn fast_floor(x: f64) -> f64 {
    let x = x.clamp(-1e9, 1e9);
    let i = x as i64 as f64;
    if i > x {
        i - 1.0
    } else {
        i
    }
}

#[inline(always)]
fn fast_ceil(x: f64) -> f64 {
    -fast_floor(-x)
}

/// Coefficients `(A, B, C)` with `A·x + B·y + C` = the (area-normalised) edge function of
/// the edge `p → q`, i.e. the barycentric weight of the opposite vertex.
#[inline]
fn edge_coeffs(p: &[f64; 3], q: &[f64; 3], inv_area: f64) -> [f64; 3] {
    let a = -(q[1] - p[1]) * inv_area;
    let b = (q[0] - p[0]) * inv_area;
    let c = ((q[1] - p[1]) * p[0] - (q[0] - p[0]) * p[1]) * inv_area;
    [a, b, c]
}

/// One-shot convenience: renders `items` and returns the owned full-image output.
pub fn render(
    items: &[RenderItem],
    k: &Intrinsics,
    opts: &RenderOptions,
    shading: &Shading,
) -> RenderOutput {
    let mut r = Renderer::new();
    r.render(items, k, opts);
    r.output(items, k, shading)
}

/// What a camera sees of one object: depth (mm, full image), its visible pixels and their
/// true object coordinates (model frame, mm). Used by tests and the `gt` coordinate source.
#[derive(Debug, Clone)]
pub struct Observation {
    pub depth: Vec<f32>,
    pub pixels: Vec<(u32, u32)>,
    pub coords: Vec<Point3<f64>>,
}

/// Renders `items` and returns the observation of the item with label `label`.
pub fn observe(items: &[RenderItem], label: u16, k: &Intrinsics) -> Observation {
    let mut r = Renderer::new();
    r.render(items, k, &RenderOptions::default());
    let mut depth = vec![0.0f32; (k.width * k.height) as usize];
    let mut pixels = Vec::new();
    let mut coords = Vec::new();
    if let Some((x0, y0, x1, y1)) = r.touched() {
        for y in y0..y1 {
            for x in x0..x1 {
                let d = r.depth(x, y);
                if d > 0.0 {
                    depth[(y * k.width + x) as usize] = d;
                    if r.label(x, y) == label {
                        pixels.push((x, y));
                        coords.push(r.xyz(items, x, y).expect("drawn pixel has coordinates"));
                    }
                }
            }
        }
    }
    Observation {
        depth,
        pixels,
        coords,
    }
}
