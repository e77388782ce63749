//! Feature maps to RGB: the three principal components of the D-channel features, fitted jointly
//! on all maps given (so two images of a pair share one colour basis and can be compared by eye),
//! each stretched from its 2nd to its 98th percentile to 0..255.

use nalgebra::{DMatrix, SymmetricEigen};

/// A `[D, H, W]` feature map on the host.
pub struct FeatureMap<'a> {
    pub data: &'a [f32],
    pub channels: usize,
    pub width: usize,
    pub height: usize,
}

/// One RGB image per map, in the given order.
pub fn pca_rgb(maps: &[FeatureMap]) -> Vec<image::RgbImage> {
    let d = maps.first().map_or(0, |m| m.channels);
    let total: usize = maps.iter().map(|m| m.width * m.height).sum();
    let mut mean = vec![0.0f64; d];
    for m in maps {
        let n = m.width * m.height;
        for (c, mc) in mean.iter_mut().enumerate() {
            *mc += m.data[c * n..(c + 1) * n]
                .iter()
                .map(|v| f64::from(*v))
                .sum::<f64>();
        }
    }
    mean.iter_mut().for_each(|v| *v /= total.max(1) as f64);
    let mut cov = DMatrix::<f64>::zeros(d, d);
    let mut x = vec![0.0f64; d];
    for m in maps {
        let n = m.width * m.height;
        for p in 0..n {
            for c in 0..d {
                x[c] = f64::from(m.data[c * n + p]) - mean[c];
            }
            for i in 0..d {
                for j in i..d {
                    cov[(i, j)] += x[i] * x[j];
                }
            }
        }
    }
    for i in 0..d {
        for j in 0..i {
            cov[(i, j)] = cov[(j, i)];
        }
    }
    let eig = SymmetricEigen::new(cov);
    let mut order: Vec<usize> = (0..d).collect();
    order.sort_by(|a, b| eig.eigenvalues[*b].total_cmp(&eig.eigenvalues[*a]));
    let axes: Vec<Vec<f64>> = (0..3)
        .map(|k| match order.get(k) {
            Some(&i) => eig.eigenvectors.column(i).iter().copied().collect(),
            None => vec![0.0; d],
        })
        .collect();
    // Project every pixel, then stretch each component over all maps.
    let proj: Vec<Vec<[f64; 3]>> = maps
        .iter()
        .map(|m| {
            let n = m.width * m.height;
            (0..n)
                .map(|p| {
                    std::array::from_fn(|k| {
                        (0..d)
                            .map(|c| (f64::from(m.data[c * n + p]) - mean[c]) * axes[k][c])
                            .sum()
                    })
                })
                .collect()
        })
        .collect();
    let ranges: Vec<(f64, f64)> = (0..3)
        .map(|k| {
            let mut v: Vec<f64> = proj.iter().flatten().map(|p| p[k]).collect();
            v.sort_by(f64::total_cmp);
            if v.is_empty() {
                return (0.0, 1.0);
            }
            let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
            let (lo, hi) = (at(0.02), at(0.98));
            (lo, if hi > lo { hi } else { lo + 1.0 })
        })
        .collect();
    maps.iter()
        .zip(&proj)
        .map(|(m, p)| {
            image::RgbImage::from_fn(m.width as u32, m.height as u32, |x, y| {
                let q = p[y as usize * m.width + x as usize];
                image::Rgb(std::array::from_fn(|k| {
                    let (lo, hi) = ranges[k];
                    ((q[k] - lo) / (hi - lo) * 255.0).clamp(0.0, 255.0) as u8
                }))
            })
        })
        .collect()
}

/// Images side by side (same height assumed; shorter ones are padded black).
pub fn side_by_side(images: &[image::RgbImage]) -> image::RgbImage {
    let w: u32 = images.iter().map(|i| i.width()).sum();
    let h = images.iter().map(|i| i.height()).max().unwrap_or(0);
    let mut out = image::RgbImage::new(w.max(1), h.max(1));
    let mut x0 = 0;
    for img in images {
        image::imageops::replace(&mut out, img, i64::from(x0), 0);
        x0 += img.width();
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A map whose only variation is along one channel direction puts it on the first component:
    /// red follows x, and both maps share the colour scale.
    #[test]
    fn first_component_follows_the_dominant_direction() {
        let (w, h, d) = (8usize, 4usize, 3usize);
        let mk = |offset: f32| -> Vec<f32> {
            let mut v = vec![0.0f32; d * w * h];
            for y in 0..h {
                for x in 0..w {
                    let s = x as f32 + offset;
                    v[y * w + x] = s; // channel 0
                    v[w * h + y * w + x] = s; // channel 1 (same direction)
                    v[2 * w * h + y * w + x] = 0.01 * y as f32;
                }
            }
            v
        };
        let (a, b) = (mk(0.0), mk(4.0));
        let imgs = pca_rgb(&[
            FeatureMap {
                data: &a,
                channels: d,
                width: w,
                height: h,
            },
            FeatureMap {
                data: &b,
                channels: d,
                width: w,
                height: h,
            },
        ]);
        let red = |img: &image::RgbImage, x: u32| i32::from(img.get_pixel(x, 0)[0]);
        // Monotone in x (up to the sign of the eigenvector), and b continues a's scale.
        let sa: Vec<i32> = (0..w as u32).map(|x| red(&imgs[0], x)).collect();
        let sign = (sa[w - 1] - sa[0]).signum();
        assert_ne!(sign, 0);
        assert!(sa.windows(2).all(|p| (p[1] - p[0]) * sign >= 0), "{sa:?}");
        assert!((red(&imgs[1], 7) - red(&imgs[0], 0)) * sign > 200);
        assert_eq!(side_by_side(&imgs).dimensions(), (16, 4));
    }
}
