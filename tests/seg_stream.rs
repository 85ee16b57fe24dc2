//! The segmentation stream: every target's mask is exactly the pixels where that object is
//! drawn in front, boxes are the masks' boxes, classes are the drawn objects', masks are
//! disjoint, occlusions happen, and sample `i` is the same every time; with depth, each
//! target's depth is the drawn surface's (up to the sensor model) and the input's depth planes
//! say which pixels have one.
//! `IPOSE_DUMP=DIR` writes the images and their label maps for a look.

use ipose::base::camera::Intrinsics;
use ipose::data::builtin::builtin_models;
use ipose::data::synth::Backgrounds;
use ipose::nets::seg::net::SegNetConfig;
use ipose::nets::seg::stream::{SegGenerator, SegGeneratorSpec, SegInspection, SegStreamConfig};
use ipose::render::{RenderItem, RenderOptions, Renderer};

fn generator(workers_seed: u64) -> SegGenerator {
    generator_with(workers_seed, false)
}

fn generator_with(workers_seed: u64, depth: bool) -> SegGenerator {
    generator_cfg(workers_seed, depth, SegStreamConfig::default())
}

fn generator_cfg(workers_seed: u64, depth: bool, cfg: SegStreamConfig) -> SegGenerator {
    generator_distractors(workers_seed, depth, cfg, builtin_models())
}

fn generator_distractors(
    workers_seed: u64,
    depth: bool,
    cfg: SegStreamConfig,
    distractors: Vec<ipose::base::object::ObjectModel>,
) -> SegGenerator {
    let models = ipose::data::lmo::models().unwrap();
    let bg = ipose::util::shared_or_skip("backgrounds")
        .map(|p| Backgrounds::load(Some(&p)).unwrap())
        .unwrap_or_else(|| Backgrounds::load(None).unwrap());
    SegGenerator::new(SegGeneratorSpec {
        cfg,
        width: 256,
        height: 192,
        k: Intrinsics::linemod(),
        models: &models,
        distractors,
        backgrounds: bg,
        seed: workers_seed,
        depth,
        // As `[net]` is by default.
        reliefs: SegNetConfig {
            depth,
            ..Default::default()
        }
        .reliefs(),
        colour: Default::default(),
    })
    .unwrap()
}

/// Mean absolute difference (0–255, over the channels) between horizontally adjacent pixels
/// that both show the same distractor, and how many pairs, over images `0..n`.
fn distractor_texture(g: &SegGenerator, n: u64) -> (f64, usize) {
    let (w, h) = (g.width, g.height);
    let (mut sum, mut pairs) = (0.0, 0usize);
    for i in 0..n {
        let x = g.inspect(i, false).unwrap();
        for y in 0..h {
            for xx in 0..w - 1 {
                let (a, b) = (x.labels[y * w + xx], x.labels[y * w + xx + 1]);
                let (Some(a), Some(b)) = (a, b) else { continue };
                if a != b || x.objects[a].class.is_some() {
                    continue;
                }
                let (p, q) = (
                    x.rgb.get_pixel(xx as u32, y as u32).0,
                    x.rgb.get_pixel(xx as u32 + 1, y as u32).0,
                );
                sum += (0..3)
                    .map(|c| (p[c] as f64 - q[c] as f64).abs())
                    .sum::<f64>()
                    / 3.0;
                pairs += 1;
            }
        }
    }
    (sum / pairs.max(1) as f64, pairs)
}

/// Random shapes (`data::builtin::random_shape`) are real meshes that differ in size and form
/// (from sharp-ridged to box-like: the share of its bounding box a shape fills), and the same
/// seed gives the same shapes.
#[test]
fn random_shapes_differ_in_size_and_form_and_repeat_with_the_seed() {
    use rand::SeedableRng;
    let shapes = |seed| {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        (0..32)
            .map(|_| ipose::data::builtin::random_shape(&mut rng))
            .collect::<Vec<_>>()
    };
    let a = shapes(3);
    let (mut diag, mut fill) = (Vec::new(), Vec::new());
    for m in &a {
        let (mut mn, mut mx) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
        for v in &m.vertices {
            for c in 0..3 {
                mn[c] = mn[c].min(v[c]);
                mx[c] = mx[c].max(v[c]);
            }
        }
        let ext: Vec<f64> = (0..3).map(|c| mx[c] - mn[c]).collect();
        // Signed volume of the closed mesh: positive when its faces point outwards.
        let vol: f64 = m
            .faces
            .iter()
            .map(|f| {
                let [p, q, r] = f.map(|i| m.vertices[i as usize].coords);
                p.dot(&q.cross(&r)) / 6.0
            })
            .sum();
        assert!(vol > 0.0, "a random shape's faces point inwards");
        assert!(
            ext.iter().all(|&e| (10.0..=600.0).contains(&e)),
            "extents {ext:?} mm"
        );
        diag.push(ext.iter().map(|e| e * e).sum::<f64>().sqrt());
        fill.push(vol / (ext[0] * ext[1] * ext[2]));
    }
    let range = |v: &[f64]| {
        (
            v.iter().cloned().fold(f64::INFINITY, f64::min),
            v.iter().cloned().fold(0.0, f64::max),
        )
    };
    let (d_lo, d_hi) = range(&diag);
    let (f_lo, f_hi) = range(&fill);
    println!("32 random shapes: diagonal {d_lo:.0}–{d_hi:.0} mm, box fill {f_lo:.2}–{f_hi:.2}");
    assert!(d_hi > 2.5 * d_lo, "sizes {d_lo:.0}–{d_hi:.0} mm");
    // An ellipsoid fills 0.52 of its box, an octahedron 0.17, a box 1.
    assert!(f_lo < 0.4 && f_hi > 0.7, "box fill {f_lo:.2}–{f_hi:.2}");
    let b = shapes(3);
    assert!(a.iter().zip(&b).all(|(x, y)| x.vertices == y.vertices));
    assert!(shapes(4)[0].vertices != a[0].vertices);
}

/// `distractor_shapes = N` adds N random shapes to the distractors: with no built-in
/// distractor left (all four are targets, say) the stream still draws clutter, and with
/// neither it draws none.
#[test]
fn random_distractor_shapes_are_drawn_where_no_built_in_one_is_left() {
    let cfg = |n| SegStreamConfig {
        distractors: [3, 3],
        distractor_shapes: n,
        ..Default::default()
    };
    let drawn = |g: &SegGenerator| {
        let (mut objects, mut pixels) = (0, 0);
        for i in 0..6 {
            let x = g.inspect(i, false).unwrap();
            for o in x.objects.iter().filter(|o| o.class.is_none()) {
                objects += 1;
                pixels += o.pixels;
            }
        }
        (objects, pixels)
    };
    let none = generator_distractors(2, false, cfg(0), Vec::new());
    assert_eq!(none.distractor_shapes(), 0);
    assert_eq!(drawn(&none), (0, 0));
    let random = generator_distractors(2, false, cfg(16), Vec::new());
    assert_eq!(random.distractor_shapes(), 16);
    if let Ok(d) = std::env::var("IPOSE_DUMP") {
        let g = generator_distractors(2, false, cfg(16), builtin_models());
        for i in 0..4 {
            g.inspect(i, false)
                .unwrap()
                .rgb
                .save(format!("{d}/random_distractors_{i}.png"))
                .unwrap();
        }
    }
    let (objects, pixels) = drawn(&random);
    println!("6 images, 16 random shapes: {objects} distractors, {pixels} pixels of them");
    assert!(
        objects >= 12,
        "{objects} distractors placed in 6 images of 3"
    );
    assert!(pixels > 500, "{pixels} distractor pixels in 6 images");
    // With the built-in ones: their 4 × 3 variants, then the random shapes.
    assert_eq!(
        generator_cfg(2, false, cfg(16)).distractor_shapes(),
        12 + 16
    );
    assert!(SegStreamConfig {
        distractor_shapes: 5000,
        ..Default::default()
    }
    .validate()
    .unwrap_err()
    .contains("distractor_shapes"));
}

/// `distractor_photo_prob = 1`: the distractors wear photo patches, so neighbouring pixels on
/// them differ far more than on the flat-coloured ones (shading and the camera's noise alone),
/// and the targets are drawn as before (their masks are what is drawn).
#[test]
fn photo_textured_distractors_show_texture_and_keep_the_targets() {
    let cfg = |p: f64| SegStreamConfig {
        distractors: [3, 3],
        distractor_photo_prob: p,
        ..Default::default()
    };
    let (flat, n_flat) = distractor_texture(&generator_cfg(5, false, cfg(0.0)), 12);
    let g = generator_cfg(5, false, cfg(1.0));
    let (photo, n_photo) = distractor_texture(&g, 12);
    eprintln!(
        "distractor texture: flat {flat:.2} ({n_flat} pairs), photo {photo:.2} ({n_photo} pairs)"
    );
    assert!(n_flat > 500 && n_photo > 500, "{n_flat} {n_photo}");
    assert!(photo > 1.5 * flat, "flat {flat:.2} vs photo {photo:.2}");
    let dump = std::env::var("IPOSE_DUMP").ok();
    for i in 0..4 {
        let x = g.inspect(i, false).unwrap();
        if let Some(d) = &dump {
            std::fs::create_dir_all(d).unwrap();
            x.rgb
                .save(format!("{d}/photo_distractors_{i}.png"))
                .unwrap();
        }
        assert!(!x.sample.targets.is_empty());
        for t in &x.sample.targets {
            let first = t.mask.iter().position(|&b| b).unwrap();
            let oi = x.labels[first].unwrap();
            assert_eq!(x.objects[oi].class, Some(t.class));
        }
    }
    let bad = SegStreamConfig {
        distractor_photo_prob: 1.5,
        ..Default::default()
    };
    assert!(bad
        .validate()
        .unwrap_err()
        .contains("distractor_photo_prob"));
}

#[test]
fn stream_masks_and_boxes_are_what_is_drawn() {
    let g = generator(7);
    let dump = std::env::var("IPOSE_DUMP").ok();
    let models = ipose::data::lmo::models().unwrap();
    let mut r = Renderer::new();
    let (mut targets, mut occluded, mut distractors) = (0, 0, 0);
    for i in 0..16 {
        let x = g.inspect(i, false).unwrap();
        let (w, h) = (g.width, g.height);
        assert_eq!(x.sample.input.len(), 3 * w * h);
        distractors += x.objects.iter().filter(|o| o.class.is_none()).count();
        let mut seen = vec![false; w * h];
        for t in &x.sample.targets {
            // The object this mask belongs to: the one whose label fills it.
            let first = t.mask.iter().position(|&b| b).unwrap();
            let oi = x.labels[first].unwrap();
            let o = &x.objects[oi];
            assert_eq!(o.class, Some(t.class), "image {i}: class");
            for (p, &b) in t.mask.iter().enumerate() {
                assert_eq!(b, x.labels[p] == Some(oi), "image {i}: mask ≠ drawn pixels");
                assert!(!(b && seen[p]), "image {i}: masks overlap");
                seen[p] |= b;
            }
            let (mut x0, mut y0, mut x1, mut y1) = (w, h, 0, 0);
            for (p, _) in t.mask.iter().enumerate().filter(|(_, &b)| b) {
                x0 = x0.min(p % w);
                y0 = y0.min(p / w);
                x1 = x1.max(p % w + 1);
                y1 = y1.max(p / w + 1);
            }
            assert_eq!(
                t.bbox,
                [x0 as f32, y0 as f32, x1 as f32, y1 as f32],
                "image {i}"
            );
            // Drawn alone, the object covers at least its mask; fewer pixels = occluded.
            let mesh = &models[t.class].mesh;
            r.render(
                &[RenderItem {
                    mesh,
                    pose: o.pose,
                    label: 1,
                }],
                &x.k,
                &RenderOptions::default(),
            );
            let alone = (0..w * h)
                .filter(|&p| r.label((p % w) as u32, (p / w) as u32) == 1)
                .count();
            let inside = t
                .mask
                .iter()
                .enumerate()
                .filter(|(p, &b)| b && r.label((p % w) as u32, (p / w) as u32) == 1)
                .count();
            let n = t.mask.iter().filter(|&&b| b).count();
            // The stream renders a decimated mesh: allow a rim of a few pixels.
            assert!(
                inside as f64 >= 0.9 * n as f64,
                "image {i}: mask outside the object"
            );
            targets += 1;
            if (n as f64) < 0.8 * alone as f64 {
                occluded += 1;
            }
        }
        if let Some(d) = &dump {
            std::fs::create_dir_all(d).unwrap();
            x.rgb.save(format!("{d}/{i:03}.png")).unwrap();
            let lab = image::RgbImage::from_fn(w as u32, h as u32, |xx, yy| {
                let l = x.labels[yy as usize * w + xx as usize];
                let c = l.map(|l| (l as u8 + 1).wrapping_mul(57)).unwrap_or(0);
                image::Rgb([c, c.wrapping_mul(3), c.wrapping_mul(7)])
            });
            lab.save(format!("{d}/{i:03}_labels.png")).unwrap();
        }
    }
    assert!(targets >= 30, "only {targets} targets in 16 images");
    assert!(
        occluded >= 5,
        "only {occluded} of {targets} targets occluded"
    );
    assert!(distractors > 0, "no distractors drawn");
    // Sample i is a function of the seed and i.
    let a = g.sample(3).unwrap();
    let b = generator(7).sample(3).unwrap();
    assert_eq!(a.input, b.input);
    assert_ne!(a.input, g.sample(4).unwrap().input);
}

#[test]
fn stream_depth_is_the_drawn_surface_and_the_planes_follow_it() {
    use ipose::nets::seg::input::{depth_input, DEPTH_PLANES, RELIEF};
    let g = generator_with(7, true);
    let rgb_only = generator(7);
    let models = ipose::data::lmo::models().unwrap();
    let (w, h) = (g.width, g.height);
    let mut r = Renderer::new();
    let (mut checked, mut far_images, mut open_images, mut blanked) = (0, 0, 0, 0);
    for i in 0..12 {
        let x = g.inspect(i, false).unwrap();
        let d = x.depth.as_ref().expect("depth rendered");
        assert_eq!(x.sample.input.len(), (3 + DEPTH_PLANES + 1) * w * h);
        // The RGB part is what the stream draws without depth, or blanked (`rgb_dropout`);
        // the planes (two and the relief) are the depth's.
        let colour = &x.sample.input[..3 * w * h];
        if colour.iter().all(|&v| v == 0.0) {
            blanked += 1;
        } else {
            assert_eq!(colour, &rgb_only.sample(i).unwrap().input[..]);
        }
        assert_eq!(
            x.sample.input[3 * w * h..],
            depth_input(d, w, h, w, h, &[RELIEF]).unwrap()[..]
        );
        // With a floor or a wall beyond the scene nearly every pixel has a depth (but the
        // sensor's dropouts); without, what lies beyond the table has none.
        let coverage = d.iter().filter(|&&v| v > 0.0).count() as f64 / (w * h) as f64;
        if coverage > 0.95 {
            far_images += 1;
        } else if coverage < 0.9 {
            open_images += 1;
        }
        for t in &x.sample.targets {
            let first = t.mask.iter().position(|&b| b).unwrap();
            let o = &x.objects[x.labels[first].unwrap()];
            r.render(
                &[RenderItem {
                    mesh: &models[t.class].mesh,
                    pose: o.pose,
                    label: 1,
                }],
                &x.k,
                &RenderOptions::default(),
            );
            // Where the object is drawn and the sensor kept a depth, the depth is the
            // surface's: the noise is 1–5 mm at 0.35–1.5 m and the decimated mesh differs
            // from the full one by a few mm.
            let mut errs: Vec<f32> = t
                .mask
                .iter()
                .enumerate()
                .filter(|(p, &b)| b && d[*p] > 0.0 && r.label((p % w) as u32, (p / w) as u32) == 1)
                .map(|(p, _)| (d[p] - r.depth((p % w) as u32, (p / w) as u32)).abs())
                .collect();
            if errs.len() < 20 {
                continue;
            }
            errs.sort_by(f32::total_cmp);
            let med = errs[errs.len() / 2];
            assert!(med < 8.0, "image {i}: median depth error {med} mm");
            checked += 1;
        }
    }
    assert!(checked >= 20, "only {checked} targets checked");
    assert!(
        (1..12).contains(&blanked),
        "{blanked} of 12 images without colour"
    );
    assert!(
        far_images >= 2 && open_images >= 2,
        "of 12 images {far_images} have a depth nearly everywhere, {open_images} miss it beyond the scene"
    );
}

/// Images `0..n` of two streams that draw the same scenes and colour them differently, each
/// pair checked to have the same labels and the same targets (class and mask); written to
/// `$IPOSE_DUMP` as `{tag}_{i}.png` when it is set.
fn same_scenes(
    a: &SegGenerator,
    b: &SegGenerator,
    n: u64,
    tags: [&str; 2],
) -> Vec<(SegInspection, SegInspection)> {
    let dump = std::env::var("IPOSE_DUMP").ok();
    (0..n)
        .map(|i| {
            let x = a.inspect(i, false).unwrap();
            let y = b.inspect(i, false).unwrap();
            if let Some(d) = &dump {
                std::fs::create_dir_all(d).unwrap();
                x.rgb.save(format!("{d}/{}_{i}.png", tags[0])).unwrap();
                y.rgb.save(format!("{d}/{}_{i}.png", tags[1])).unwrap();
            }
            assert_eq!(x.labels, y.labels, "image {i}");
            assert_eq!(x.sample.targets.len(), y.sample.targets.len(), "image {i}");
            for (tx, ty) in x.sample.targets.iter().zip(&y.sample.targets) {
                assert_eq!((tx.class, &tx.mask), (ty.class, &ty.mask), "image {i}");
            }
            (x, y)
        })
        .collect()
}

/// `shadow_prob`: an image drawn with shadows is the same image drawn without them (a
/// vanishing `shadow_prob` makes the same random draws) up to darker pixels where the
/// lights are blocked — the same targets and masks, many pixels darker, almost none brighter
/// (the camera noise and JPEG are drawn alike; JPEG blocks around a new shadow edge may move a
/// few pixels either way).
#[test]
fn shadows_darken_the_same_scene_and_change_no_mask() {
    let cfg = |p: f64| SegStreamConfig {
        shadow_prob: p,
        paste_prob: 0.0,
        ..Default::default()
    };
    let lit = generator_cfg(11, false, cfg(1e-12));
    let shadowed = generator_cfg(11, false, cfg(1.0));
    let (mut darker, mut brighter, mut total) = (0usize, 0usize, 0usize);
    for (a, b) in same_scenes(&lit, &shadowed, 6, ["shadow_off", "shadow_on"]) {
        for (p, q) in a.rgb.pixels().zip(b.rgb.pixels()) {
            let l = |x: [u8; 3]| x.iter().map(|&v| v as i32).sum::<i32>();
            let d = l(q.0) - l(p.0);
            darker += (d < -30) as usize;
            brighter += (d > 30) as usize;
            total += 1;
        }
    }
    eprintln!("of {total} pixels: {darker} darker, {brighter} brighter by > 10 levels");
    assert!(darker as f64 > 0.01 * total as f64, "{darker} of {total}");
    assert!(
        brighter as f64 * 10.0 < darker as f64,
        "{brighter} brighter, {darker} darker"
    );
    let bad = SegStreamConfig {
        shadow_prob: -0.1,
        ..Default::default()
    };
    assert!(bad.validate().unwrap_err().contains("shadow_prob"));
}

/// `appearance.grey_prob`: an image turned grey is the same image (a vanishing `grey_prob`
/// makes the same random draws) with every pixel's Rec. 601 luma in its three channels —
/// the same targets and masks — and a share of 1/2 turns some images grey and leaves others.
#[test]
fn grey_samples_are_the_same_scene_in_luma_and_change_no_mask() {
    use ipose::data::appearance::AppearanceConfig;
    let cfg = |p: f64| SegStreamConfig {
        appearance: AppearanceConfig {
            grey_prob: p,
            ..Default::default()
        },
        ..Default::default()
    };
    let colour = generator_cfg(13, false, cfg(1e-12));
    let grey = generator_cfg(13, false, cfg(1.0));
    let luma =
        |x: [u8; 3]| (0.299 * x[0] as f64 + 0.587 * x[1] as f64 + 0.114 * x[2] as f64).round();
    let (mut coloured, mut off, mut total) = (0usize, 0usize, 0usize);
    for (a, b) in same_scenes(&colour, &grey, 4, ["grey_off", "grey_on"]) {
        for (p, q) in a.rgb.pixels().zip(b.rgb.pixels()) {
            let spread = p.0.iter().max().unwrap() - p.0.iter().min().unwrap();
            coloured += (spread > 20) as usize;
            assert!(
                q.0[0] == q.0[1] && q.0[1] == q.0[2],
                "a grey pixel {:?}",
                q.0
            );
            off += ((q.0[0] as f64 - luma(p.0)).abs() > 1.0) as usize;
            total += 1;
        }
    }
    eprintln!("of {total} pixels: {coloured} coloured before, {off} off their luma");
    assert!(
        coloured as f64 > 0.05 * total as f64,
        "{coloured} of {total} coloured"
    );
    assert_eq!(
        off, 0,
        "{off} of {total} grey pixels are not the colour image's luma"
    );
    // A share of 1/2: of 12 images, some grey and some not.
    let half = generator_cfg(13, false, cfg(0.5));
    let greys = (0..12u64)
        .filter(|&i| {
            let x = half.inspect(i, false).unwrap();
            x.rgb.pixels().all(|q| q.0[0] == q.0[1] && q.0[1] == q.0[2])
        })
        .count();
    assert!((1..12).contains(&greys), "{greys} of 12 images grey");
    assert!(cfg(1.5).validate().unwrap_err().contains("grey_prob"));
}

#[test]
fn decoding_the_photos_darkens_the_background_and_leaves_the_targets() {
    // Without photos every background is procedural, and nothing is decoded.
    if ipose::util::shared_or_skip("backgrounds").is_none() {
        return;
    }
    // One power for every image, so both streams draw the same scenes (a range draws γ).
    let cfg = |g: f32| SegStreamConfig {
        photo_gamma: [g, g],
        distractors: [0, 0],
        // The contrast is about the image's mean, which the background moves.
        appearance: ipose::data::appearance::AppearanceConfig {
            contrast: [1.0, 1.0],
            ..Default::default()
        },
        ..Default::default()
    };
    let as_is = generator_cfg(17, false, cfg(1.0));
    let decoded = generator_cfg(17, false, cfg(2.2));
    let l = |x: [u8; 3]| x.iter().map(|&v| v as f64).sum::<f64>() / 3.0;
    let (mut darker, mut n_bg, mut moved, mut n_obj) = (0.0, 0usize, 0usize, 0usize);
    for (a, b) in same_scenes(&as_is, &decoded, 6, ["photo_as_is", "photo_decoded"]) {
        let w = a.rgb.width() as usize;
        let h = a.labels.len() / w;
        // The label of every pixel within `r` of (x, y), if they all share one.
        let uniform = |j: usize, r: i64| {
            let (x, y) = ((j % w) as i64, (j / w) as i64);
            let first = a.labels[j];
            (-r..=r).all(|dy| {
                (-r..=r).all(|dx| {
                    let (xx, yy) = (x + dx, y + dy);
                    xx < 0
                        || yy < 0
                        || xx as usize >= w
                        || yy as usize >= h
                        || a.labels[yy as usize * w + xx as usize] == first
                })
            })
        };
        for (j, (p, q)) in a.rgb.pixels().zip(b.rgb.pixels()).enumerate() {
            // Pixels two or more pixels inside an object, or from every object (the
            // camera's blur and JPEG mix the two at an edge).
            if !uniform(j, 2) {
                continue;
            }
            if a.labels[j].is_some() {
                moved += ((l(q.0) - l(p.0)).abs() > 8.0) as usize;
                n_obj += 1;
            } else {
                darker += l(p.0) - l(q.0);
                n_bg += 1;
            }
        }
    }
    let darker = darker / n_bg as f64;
    eprintln!(
        "{n_bg} background pixels darker by {darker:.1} levels on average; {moved} of {n_obj} object pixels moved by > 8"
    );
    assert!(n_obj > 1000 && n_bg > 10_000, "{n_obj} {n_bg}");
    assert!(
        darker > 20.0,
        "background darkened by {darker:.1} levels only"
    );
    assert!(
        (moved as f64) < 0.01 * n_obj as f64,
        "{moved} of {n_obj} object pixels changed"
    );
    let bad = SegStreamConfig {
        photo_gamma: [1.0, 9.0],
        ..Default::default()
    };
    assert!(bad.validate().unwrap_err().contains("photo_gamma"));
}

#[test]
fn a_display_tone_lifts_the_rendered_pixels_and_leaves_the_photo() {
    // One power for every image, so both streams draw the same scenes (a range draws γ).
    let cfg = |g: f32| SegStreamConfig {
        shade_gamma: [g, g],
        paste_prob: 1.0,
        ..Default::default()
    };
    let linear = generator_cfg(13, false, cfg(1.0));
    let encoded = generator_cfg(13, false, cfg(1.0 / 2.2));
    let l = |x: [u8; 3]| x.iter().map(|&v| v as f64).sum::<f64>() / 3.0;
    let (mut lift, mut n_obj, mut moved, mut n_bg) = (0.0, 0usize, 0usize, 0usize);
    for (a, b) in same_scenes(&linear, &encoded, 6, ["tone_linear", "tone_display"]) {
        let w = a.rgb.width() as usize;
        for (j, (p, q)) in a.rgb.pixels().zip(b.rgb.pixels()).enumerate() {
            // Pixels of objects, and photo pixels two or more pixels from any object (the
            // camera's blur and JPEG mix the two at an edge).
            let near = |r: i64| {
                let (x, y) = ((j % w) as i64, (j / w) as i64);
                (-r..=r).any(|dy| {
                    (-r..=r).any(|dx| {
                        let (xx, yy) = (x + dx, y + dy);
                        xx >= 0
                            && yy >= 0
                            && (xx as usize) < w
                            && ((yy as usize) * w + (xx as usize)) < a.labels.len()
                            && a.labels[yy as usize * w + xx as usize].is_some()
                    })
                })
            };
            if a.labels[j].is_some() {
                lift += l(q.0) - l(p.0);
                n_obj += 1;
            } else if !near(2) {
                moved += ((l(q.0) - l(p.0)).abs() > 8.0) as usize;
                n_bg += 1;
            }
        }
    }
    let lift = lift / n_obj as f64;
    eprintln!(
        "{n_obj} object pixels brighter by {lift:.1} levels on average; {moved} of {n_bg} photo pixels moved by > 8"
    );
    assert!(n_obj > 1000 && n_bg > 10_000, "{n_obj} {n_bg}");
    assert!(lift > 20.0, "object pixels lifted by {lift:.1} levels only");
    assert!(
        (moved as f64) < 0.01 * n_bg as f64,
        "{moved} of {n_bg} photo pixels changed"
    );
    let bad = SegStreamConfig {
        shade_gamma: [0.1, 1.0],
        ..Default::default()
    };
    assert!(bad.validate().unwrap_err().contains("shade_gamma"));
}
