//! The procedural town: a grid of blocks separated by streets, with lane markings and crosswalks,
//! raised sidewalks, buildings with textured facades, street lights, trees, clutter and parked cars.
//!
//! World frame: z up, metres; intersection `(i, j)` is at `(i * block_x, j * block_y)`.
//! The town depends on the seed only, never on the weather.

use std::collections::BTreeMap;

use image::RgbImage;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use relockit_core::ply::TriMesh;

use crate::config::TownConfig;
use crate::mesh::{BoxUv, push_box, push_ground_rect, push_icosphere, push_quad};
use crate::textures::{self as tex, SurfaceKind};
use nalgebra::Vector3;

/// How light leaves a surface.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Finish {
    Matte,
    /// Glossy paint or glass with GGX roughness `alpha`.
    Glossy(f64),
    /// A diffuse emitter with this radiance (markers).
    Emitter([f64; 3]),
}

/// The material of a mesh group: a texture (by name) or a flat colour.
#[derive(Clone, Debug, PartialEq)]
pub struct Material {
    pub texture: Option<String>,
    pub rgb: [f64; 3],
    pub kind: SurfaceKind,
    pub finish: Finish,
}

/// One mesh file with one material.
#[derive(Clone, Debug)]
pub struct MeshGroup {
    pub name: String,
    pub mesh: TriMesh,
    pub material: Material,
}

/// The generated town.
#[derive(Clone, Debug)]
pub struct Town {
    /// Mesh groups by name (sorted, so output order is stable).
    pub groups: BTreeMap<String, MeshGroup>,
    /// Base textures by name.
    pub textures: BTreeMap<String, RgbImage>,
    /// Street-light bulb positions (world frame).
    pub lamps: Vec<[f64; 3]>,
    pub block_size: [f64; 2],
    pub road_width: f64,
}

impl Town {
    /// World position of intersection `(i, j)`.
    pub fn intersection(&self, ij: [u32; 2]) -> [f64; 2] {
        [
            ij[0] as f64 * self.block_size[0],
            ij[1] as f64 * self.block_size[1],
        ]
    }

    fn group(&mut self, name: &str, material: Material) -> &mut TriMesh {
        &mut self
            .groups
            .entry(name.to_string())
            .or_insert_with(|| MeshGroup {
                name: name.to_string(),
                mesh: TriMesh::default(),
                material,
            })
            .mesh
    }
}

/// Mean linear albedo of a material (texture mean, sRGB decoded by squaring).
pub fn material_albedo(m: &Material, town: &Town) -> [f64; 3] {
    match &m.texture {
        Some(t) => town.textures.get(t).map_or([0.5; 3], |img| {
            let mut s = [0.0; 3];
            for p in img.pixels() {
                for (acc, v) in s.iter_mut().zip(p.0) {
                    *acc += (f64::from(v) / 255.0).powi(2);
                }
            }
            let n = f64::from((img.width() * img.height()).max(1));
            s.map(|v| v / n)
        }),
        None => m.rgb,
    }
}

fn textured(name: &str, kind: SurfaceKind) -> Material {
    Material {
        texture: Some(name.to_string()),
        rgb: [1.0; 3],
        kind,
        finish: Finish::Matte,
    }
}

fn colour(rgb: [f64; 3], finish: Finish) -> Material {
    Material {
        texture: None,
        rgb,
        kind: SurfaceKind::Other,
        finish,
    }
}

const SIDEWALK_HEIGHT: f64 = 0.15;
const CAR_COLOURS: [[f64; 3]; 6] = [
    [0.6, 0.05, 0.04],
    [0.05, 0.12, 0.4],
    [0.75, 0.75, 0.72],
    [0.05, 0.05, 0.05],
    [0.12, 0.3, 0.12],
    [0.7, 0.55, 0.1],
];

/// Builds the town from its configuration; `extra_facades` are user textures appended to the
/// procedural ones.
pub fn build_town(
    cfg: &TownConfig,
    seed: u64,
    extra_facades: &[RgbImage],
    markers: &[([f64; 3], f64, [f64; 3])],
) -> Town {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7a0e_5eed);
    let ppm = cfg.texture_px_per_m;
    let rw = cfg.road_width_m;
    let sw = cfg.sidewalk_width_m;
    let [bx, by] = cfg.block_size_m;
    let (nx, ny) = (cfg.blocks[0], cfg.blocks[1]);
    let mut town = Town {
        groups: BTreeMap::new(),
        textures: BTreeMap::new(),
        lamps: Vec::new(),
        block_size: cfg.block_size_m,
        road_width: rw,
    };
    let texture = |town: &mut Town, name: &str, img: RgbImage| {
        town.textures.insert(name.to_string(), img);
    };
    texture(&mut town, "road", tex::road(rw, ppm, seed + 1));
    texture(&mut town, "crosswalk", tex::crosswalk(ppm, seed + 2));
    texture(&mut town, "asphalt", tex::asphalt(ppm, seed + 3));
    texture(&mut town, "pavers", tex::pavers(ppm, seed + 4));
    texture(&mut town, "grass", tex::grass(ppm, seed + 5));
    texture(&mut town, "roof", tex::roof(ppm, seed + 6));
    texture(&mut town, "bark", tex::bark(ppm, seed + 7));
    texture(&mut town, "leaves", tex::leaves(seed + 8));
    let mut facades = Vec::new();
    for k in 0..cfg.facade_textures {
        let name = format!("facade_{k}");
        texture(
            &mut town,
            &name,
            tex::facade(k, ppm, seed + 100 + u64::from(k)),
        );
        facades.push(name);
    }
    for (k, img) in extra_facades.iter().enumerate() {
        let name = format!("facade_extra_{k}");
        texture(&mut town, &name, img.clone());
        facades.push(name);
    }

    let (x_max, y_max) = (nx as f64 * bx, ny as f64 * by);
    let margin = 60.0;
    push_ground_rect(
        town.group("ground", textured("grass", SurfaceKind::Ground)),
        [-margin, -margin],
        [x_max + margin, y_max + margin],
        -0.05,
        [tex::GRASS_TILE_M; 2],
    );

    // Streets between intersections, with crosswalks at both ends, and the intersections.
    let h = rw / 2.0;
    let crosswalk_len = 3.0;
    for j in 0..=ny {
        for i in 0..=nx {
            let (x, y) = (i as f64 * bx, j as f64 * by);
            push_ground_rect(
                town.group("intersection", textured("asphalt", SurfaceKind::Ground)),
                [x - h, y - h],
                [x + h, y + h],
                0.0,
                [tex::CROSSWALK_TILE_M; 2],
            );
            if i < nx {
                street(&mut town, [x + h, y], [x + bx - h, y], rw, crosswalk_len);
            }
            if j < ny {
                street(&mut town, [x, y + h], [x, y + by - h], rw, crosswalk_len);
            }
        }
    }

    // Blocks: a raised sidewalk slab, buildings around its rim, street furniture at the curb.
    for j in 0..ny {
        for i in 0..nx {
            let (x0, y0) = (i as f64 * bx + h, j as f64 * by + h);
            let (x1, y1) = ((i + 1) as f64 * bx - h, (j + 1) as f64 * by - h);
            let (mut curb, mut top) = (TriMesh::default(), TriMesh::default());
            push_box(
                &mut curb,
                &mut top,
                [(x0 + x1) / 2.0, (y0 + y1) / 2.0],
                -0.05,
                [x1 - x0, y1 - y0, SIDEWALK_HEIGHT + 0.05],
                0.0,
                BoxUv::uniform(tex::PAVER_TILE_M),
            );
            town.group("curb", colour([0.55, 0.55, 0.53], Finish::Matte))
                .append(&curb);
            town.group("sidewalk", textured("pavers", SurfaceKind::Ground))
                .append(&top);
            buildings(
                &mut town,
                &mut rng,
                cfg,
                &facades,
                [x0 + sw, y0 + sw],
                [x1 - sw, y1 - sw],
            );
            furniture(&mut town, &mut rng, cfg, [x0, y0], [x1, y1]);
        }
    }
    parked_cars(&mut town, &mut rng, cfg);
    for (k, (p, r, radiance)) in markers.iter().enumerate() {
        let m = town.group(
            &format!("marker_{k}"),
            colour([0.0; 3], Finish::Emitter(*radiance)),
        );
        push_icosphere(m, *p, [*r; 3], 2);
    }
    town
}

/// A street segment from `a` to `b` (axis-aligned centre line), with crosswalks at both ends.
fn street(town: &mut Town, a: [f64; 2], b: [f64; 2], rw: f64, crosswalk_len: f64) {
    let along_x = (b[1] - a[1]).abs() < 1e-9;
    let dir: Vector3<f64> = if along_x { Vector3::x() } else { Vector3::y() };
    let left = Vector3::new(-dir.y, dir.x, 0.0);
    let (pa, pb) = (Vector3::new(a[0], a[1], 0.0), Vector3::new(b[0], b[1], 0.0));
    let len = (pb - pa).norm();
    let h = rw / 2.0;
    // u across the road (0 at the right edge, 1 at the left), v along it.
    let corner = |s: f64, side: f64, z: f64| pa + dir * s + left * side + Vector3::new(0.0, 0.0, z);
    let s0 = if along_x { a[0] } else { a[1] };
    let v = |s: f64| (s0 + s) / tex::ROAD_TILE_ALONG_M;
    let road_mat = textured("road", SurfaceKind::Ground);
    push_quad(
        town.group("road", road_mat),
        [
            corner(0.0, -h, 0.0),
            corner(len, -h, 0.0),
            corner(len, h, 0.0),
            corner(0.0, h, 0.0),
        ],
        [[0.0, v(0.0)], [0.0, v(len)], [1.0, v(len)], [1.0, v(0.0)]],
    );
    let cw = tex::CROSSWALK_TILE_M;
    for s in [0.5, len - 0.5 - crosswalk_len] {
        let z = 0.01;
        push_quad(
            town.group("crosswalk", textured("crosswalk", SurfaceKind::Ground)),
            [
                corner(s, -h, z),
                corner(s + crosswalk_len, -h, z),
                corner(s + crosswalk_len, h, z),
                corner(s, h, z),
            ],
            [
                [0.0, 0.0],
                [0.0, crosswalk_len / cw],
                [rw / cw, crosswalk_len / cw],
                [rw / cw, 0.0],
            ],
        );
    }
}

/// Buildings along the four sides of the block interior `[lo, hi]`, fronts on the sidewalk line.
fn buildings(
    town: &mut Town,
    rng: &mut ChaCha8Rng,
    cfg: &TownConfig,
    facades: &[String],
    lo: [f64; 2],
    hi: [f64; 2],
) {
    let d_max = cfg.building_depth_m[1];
    // (start, end, fixed coordinate, along x?, facing sign)
    let sides = [
        (lo[0], hi[0], lo[1], true, -1.0),
        (lo[0], hi[0], hi[1], true, 1.0),
        (lo[1] + d_max, hi[1] - d_max, lo[0], false, -1.0),
        (lo[1] + d_max, hi[1] - d_max, hi[0], false, 1.0),
    ];
    for (start, end, fixed, along_x, facing) in sides {
        let mut s = start;
        let [w_min, w_max] = cfg.building_width_m;
        while end - s >= w_min {
            let mut w = rng.random_range(w_min..=w_max).min(end - s);
            if end - s - w < w_min {
                w = end - s;
            }
            let gap = if rng.random_bool(0.25) {
                rng.random_range(0.8..2.5f64).min(w - w_min)
            } else {
                0.0
            };
            let depth = rng.random_range(cfg.building_depth_m[0]..=d_max);
            let floors_min = (cfg.building_height_m[0] / 3.0).ceil().max(1.0) as u32;
            let floors_max = ((cfg.building_height_m[1] / 3.0).floor() as u32).max(floors_min);
            let height = 3.0 * rng.random_range(floors_min..=floors_max) as f64;
            let bw = w - gap;
            let mid = s + gap / 2.0 + bw / 2.0;
            let inward = fixed - facing * depth / 2.0;
            let (center, size) = if along_x {
                ([mid, inward], [bw, depth, height])
            } else {
                ([inward, mid], [depth, bw, height])
            };
            let facade = facades[rng.random_range(0..facades.len())].clone();
            let (mut walls, mut roof) = (TriMesh::default(), TriMesh::default());
            push_box(
                &mut walls,
                &mut roof,
                center,
                0.0,
                size,
                0.0,
                BoxUv {
                    side_tile_m: tex::FACADE_TILE_M,
                    top_tile_m: [tex::ROOF_TILE_M; 2],
                    u_offset: rng.random_range(0..4) as f64 * 0.25,
                },
            );
            town.group(&facade, textured(&facade, SurfaceKind::Other))
                .append(&walls);
            town.group("roof", textured("roof", SurfaceKind::Ground))
                .append(&roof);
            s += w;
        }
    }
}

/// Street lights, trees and clutter on the sidewalk near the curb of block `[lo, hi]` (curb line).
fn furniture(town: &mut Town, rng: &mut ChaCha8Rng, cfg: &TownConfig, lo: [f64; 2], hi: [f64; 2]) {
    let z0 = SIDEWALK_HEIGHT;
    let mut placed: Vec<[f64; 2]> = Vec::new();
    // Each side: start corner, direction along the curb, inward normal.
    let sides = [
        ([lo[0], lo[1]], [1.0, 0.0], [0.0, 1.0], hi[0] - lo[0]),
        ([hi[0], hi[1]], [-1.0, 0.0], [0.0, -1.0], hi[0] - lo[0]),
        ([lo[0], hi[1]], [0.0, -1.0], [1.0, 0.0], hi[1] - lo[1]),
        ([hi[0], lo[1]], [0.0, 1.0], [-1.0, 0.0], hi[1] - lo[1]),
    ];
    for (origin, dir, inward, len) in sides {
        let at = |s: f64, off: f64| {
            [
                origin[0] + dir[0] * s + inward[0] * off,
                origin[1] + dir[1] * s + inward[1] * off,
            ]
        };
        let free = |p: [f64; 2], placed: &[[f64; 2]]| {
            placed
                .iter()
                .all(|q| (p[0] - q[0]).hypot(p[1] - q[1]) > 2.0)
        };
        let yaw = dir[1].atan2(dir[0]);
        let count = |per_100: f64, rng: &mut ChaCha8Rng| {
            let mean = per_100 * len / 100.0;
            (mean.floor()
                + if rng.random_bool(mean.fract().clamp(0.0, 1.0)) {
                    1.0
                } else {
                    0.0
                }) as usize
        };
        for _ in 0..count(cfg.lights_per_100m, rng) {
            let p = at(rng.random_range(2.0..len - 2.0), 0.45);
            if !free(p, &placed) {
                continue;
            }
            placed.push(p);
            let (mut sides_m, mut top) = (TriMesh::default(), TriMesh::default());
            push_box(
                &mut sides_m,
                &mut top,
                p,
                z0,
                [0.18, 0.18, 6.2],
                yaw,
                BoxUv::uniform(1.0),
            );
            // Arm over the road and the lamp head.
            let arm = at_xy(p, inward, -0.8);
            push_box(
                &mut sides_m,
                &mut top,
                arm,
                z0 + 6.0,
                [0.12, 1.6, 0.12],
                yaw,
                BoxUv::uniform(1.0),
            );
            let head = at_xy(p, inward, -1.5);
            let mut lamp_sides = TriMesh::default();
            let mut lamp_top = TriMesh::default();
            push_box(
                &mut lamp_sides,
                &mut lamp_top,
                head,
                z0 + 5.85,
                [0.6, 0.35, 0.15],
                yaw,
                BoxUv::uniform(1.0),
            );
            town.group("pole", colour([0.3, 0.31, 0.33], Finish::Glossy(0.3)))
                .append(&sides_m);
            town.group("pole", colour([0.3, 0.31, 0.33], Finish::Glossy(0.3)))
                .append(&top);
            town.group("lamp", colour([0.9, 0.88, 0.8], Finish::Matte))
                .append(&lamp_sides);
            town.group("lamp", colour([0.9, 0.88, 0.8], Finish::Matte))
                .append(&lamp_top);
            town.lamps.push([head[0], head[1], z0 + 5.6]);
        }
        for _ in 0..count(cfg.trees_per_100m, rng) {
            let p = at(rng.random_range(2.0..len - 2.0), 1.1);
            if !free(p, &placed) {
                continue;
            }
            placed.push(p);
            let (mut bark, mut _top) = (TriMesh::default(), TriMesh::default());
            let trunk_h = rng.random_range(2.2..3.2);
            push_box(
                &mut bark,
                &mut _top,
                p,
                z0,
                [0.3, 0.3, trunk_h],
                yaw,
                BoxUv::uniform(tex::BARK_TILE_M),
            );
            town.group("trunk", textured("bark", SurfaceKind::Other))
                .append(&bark);
            let r = rng.random_range(1.3..2.0);
            let crown = town.group("crown", textured("leaves", SurfaceKind::Other));
            push_icosphere(
                crown,
                [p[0], p[1], z0 + trunk_h + r * 0.8],
                [r, r, r * 1.2],
                1,
            );
        }
        for _ in 0..count(cfg.clutter_per_100m, rng) {
            let p = at(rng.random_range(1.0..len - 1.0), rng.random_range(0.4..1.6));
            if !free(p, &placed) {
                continue;
            }
            placed.push(p);
            let (mut s, mut t) = (TriMesh::default(), TriMesh::default());
            if rng.random_bool(0.5) {
                push_box(
                    &mut s,
                    &mut t,
                    p,
                    z0,
                    [0.6, 0.6, 1.0],
                    yaw,
                    BoxUv::uniform(1.0),
                );
                town.group("bin", colour([0.08, 0.25, 0.12], Finish::Glossy(0.4)))
                    .append(&s);
                town.group("bin", colour([0.08, 0.25, 0.12], Finish::Glossy(0.4)))
                    .append(&t);
            } else {
                push_box(
                    &mut s,
                    &mut t,
                    p,
                    z0,
                    [0.2, 0.2, 0.9],
                    yaw,
                    BoxUv::uniform(1.0),
                );
                town.group("bollard", colour([0.7, 0.6, 0.1], Finish::Matte))
                    .append(&s);
                town.group("bollard", colour([0.7, 0.6, 0.1], Finish::Matte))
                    .append(&t);
            }
        }
    }
}

fn at_xy(p: [f64; 2], dir: [f64; 2], s: f64) -> [f64; 2] {
    [p[0] + dir[0] * s, p[1] + dir[1] * s]
}

/// Cars parked along both edges of every street, away from intersections.
fn parked_cars(town: &mut Town, rng: &mut ChaCha8Rng, cfg: &TownConfig) {
    let [bx, by] = cfg.block_size_m;
    let rw = cfg.road_width_m;
    let offset = rw / 2.0 - 0.95;
    let margin = rw / 2.0 + 4.5;
    let mut streets = Vec::new();
    for j in 0..=cfg.blocks[1] {
        for i in 0..cfg.blocks[0] {
            streets.push(([i as f64 * bx, j as f64 * by], [1.0, 0.0], bx));
        }
    }
    for i in 0..=cfg.blocks[0] {
        for j in 0..cfg.blocks[1] {
            streets.push(([i as f64 * bx, j as f64 * by], [0.0, 1.0], by));
        }
    }
    for (origin, dir, len) in streets {
        let usable = len - 2.0 * margin;
        if usable < 5.0 {
            continue;
        }
        for side in [-1.0, 1.0] {
            let mean = cfg.parked_cars_per_100m * usable / 100.0;
            let n =
                mean.floor() as usize + usize::from(rng.random_bool(mean.fract().clamp(0.0, 1.0)));
            let slots = (usable / 5.5).floor() as usize;
            let mut taken = vec![false; slots];
            for _ in 0..n.min(slots) {
                let k = rng.random_range(0..slots);
                if taken[k] {
                    continue;
                }
                taken[k] = true;
                let s = margin + 2.75 + k as f64 * 5.5 + rng.random_range(-0.4..0.4);
                let left = [-dir[1], dir[0]];
                let c = [
                    origin[0] + dir[0] * s + left[0] * side * offset,
                    origin[1] + dir[1] * s + left[1] * side * offset,
                ];
                let yaw = dir[1].atan2(dir[0])
                    + if rng.random_bool(0.5) {
                        0.0
                    } else {
                        std::f64::consts::PI
                    };
                let colour_k = rng.random_range(0..CAR_COLOURS.len());
                car(town, c, yaw, colour_k);
            }
        }
    }
}

fn car(town: &mut Town, c: [f64; 2], yaw: f64, colour_k: usize) {
    let (mut s, mut t) = (TriMesh::default(), TriMesh::default());
    push_box(
        &mut s,
        &mut t,
        c,
        0.3,
        [4.3, 1.8, 0.75],
        yaw,
        BoxUv::uniform(1.0),
    );
    let paint = colour(CAR_COLOURS[colour_k], Finish::Glossy(0.08));
    let name = format!("car_paint_{colour_k}");
    town.group(&name, paint.clone()).append(&s);
    town.group(&name, paint).append(&t);
    let (cos, sin) = (yaw.cos(), yaw.sin());
    let local = |x: f64, y: f64| [c[0] + cos * x - sin * y, c[1] + sin * x + cos * y];
    let (mut gs, mut gt) = (TriMesh::default(), TriMesh::default());
    push_box(
        &mut gs,
        &mut gt,
        local(-0.2, 0.0),
        1.05,
        [2.3, 1.6, 0.6],
        yaw,
        BoxUv::uniform(1.0),
    );
    town.group(
        "car_glass",
        colour([0.03, 0.035, 0.04], Finish::Glossy(0.02)),
    )
    .append(&gs);
    town.group(
        "car_glass",
        colour([0.03, 0.035, 0.04], Finish::Glossy(0.02)),
    )
    .append(&gt);
    let (mut ws, mut wt) = (TriMesh::default(), TriMesh::default());
    for (x, y) in [(1.35, 0.8), (1.35, -0.8), (-1.35, 0.8), (-1.35, -0.8)] {
        push_box(
            &mut ws,
            &mut wt,
            local(x, y),
            0.0,
            [0.65, 0.3, 0.62],
            yaw,
            BoxUv::uniform(1.0),
        );
    }
    town.group("tire", colour([0.03, 0.03, 0.03], Finish::Matte))
        .append(&ws);
    town.group("tire", colour([0.03, 0.03, 0.03], Finish::Matte))
        .append(&wt);
}
