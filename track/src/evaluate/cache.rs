//! The evaluation's per-image cache of feature pyramids and keypoints: each image through the
//! network once, kept while a later pair needs it, within a memory cap.

use std::collections::{HashMap, VecDeque};
use std::time::Instant;

use rayon::prelude::*;
use relockit_core::dataset::Dataset;
use relockit_core::pairs::Pair;

use crate::indirect::KeypointSet;
use crate::planes::Planes;
use crate::{Result, TrackError};

/// One image of the benchmark: sequence, camera, frame.
pub(super) type ImageKey = (String, String, usize);

pub(super) fn image_keys(p: &Pair) -> (ImageKey, ImageKey) {
    (
        (p.ref_sequence.clone(), p.ref_camera.clone(), p.ref_frame),
        (
            p.query_sequence.clone(),
            p.query_camera.clone(),
            p.query_frame,
        ),
    )
}

/// The feature pyramids of an evaluation's images, each computed once: an image is kept while a
/// later pair needs it, within `RELOCKIT_FEATURE_CACHE_MIB` (default 2048 MiB); over it, the
/// image needed farthest ahead is dropped (the order of the pairs is known, so this is the
/// fewest recomputations). A reference frame is shared by every query weather, a query frame by
/// every reference weather: the network runs once per image instead of twice per pair.
pub(super) struct FeatureCache<T> {
    /// The positions (in the processing order) where each image is still needed.
    uses: HashMap<ImageKey, VecDeque<usize>>,
    held: HashMap<ImageKey, T>,
    /// Computed by [`FeatureCache::prefetch`], not yet asked for.
    pending: HashMap<ImageKey, Result<T>>,
    held_bytes: usize,
    cap_bytes: usize,
    pub(super) network_s: f64,
    pub(super) computed: usize,
    pub(super) reused: usize,
}

/// What [`FeatureCache`] holds per image: a feature pyramid or a detector's keypoints.
pub(super) trait Cached: Clone + Default + Send {
    fn bytes(&self) -> usize;
}

impl Cached for Vec<Planes> {
    fn bytes(&self) -> usize {
        self.iter().map(|p| p.data.len() * 4).sum()
    }
}

impl Cached for KeypointSet {
    fn bytes(&self) -> usize {
        let d = match &self.descriptors {
            crate::indirect::Descriptors::Binary(d) => d.len() * 32,
            crate::indirect::Descriptors::Unit { values, .. } => values.len() * 4,
        };
        self.keypoints.len() * std::mem::size_of::<crate::orb::Keypoint>() + d
    }
}

impl<T: Cached> FeatureCache<T> {
    /// `keys[k]`: the reference and query image of the k-th pair processed.
    pub(super) fn new(keys: &[(ImageKey, ImageKey)]) -> FeatureCache<T> {
        let mut uses: HashMap<ImageKey, VecDeque<usize>> = HashMap::new();
        for (k, (r, q)) in keys.iter().enumerate() {
            uses.entry(r.clone()).or_default().push_back(k);
            uses.entry(q.clone()).or_default().push_back(k);
        }
        let cap_mib = std::env::var("RELOCKIT_FEATURE_CACHE_MIB")
            .ok()
            .and_then(|v| v.parse::<usize>().ok())
            .unwrap_or(2048);
        FeatureCache {
            uses,
            held: HashMap::new(),
            pending: HashMap::new(),
            held_bytes: 0,
            cap_bytes: cap_mib << 20,
            network_s: 0.0,
            computed: 0,
            reused: 0,
        }
    }

    /// Computes, in parallel, the pyramids of the images of `keys` that the cache does not hold,
    /// for the next [`FeatureCache::get`] of each (an image that cannot be read or run becomes
    /// that pair's error there).
    pub(super) fn prefetch<F: Fn(&image::RgbImage) -> Result<T> + Sync + ?Sized>(
        &mut self,
        ds: &Dataset,
        keys: impl Iterator<Item = (ImageKey, ImageKey)>,
        f: &F,
    ) {
        let mut missing: Vec<ImageKey> = keys
            .flat_map(|(r, q)| [r, q])
            .filter(|k| !self.held.contains_key(k) && !self.pending.contains_key(k))
            .collect();
        missing.sort();
        missing.dedup();
        let t0 = Instant::now();
        let fresh: Vec<(ImageKey, Result<T>)> = missing
            .into_par_iter()
            .map(|k| {
                let planes = ds
                    .rgb(&k.0, &k.1, k.2)
                    .map_err(TrackError::from)
                    .and_then(|rgb| f(&rgb));
                (k, planes)
            })
            .collect();
        self.network_s += t0.elapsed().as_secs_f64();
        self.pending.extend(fresh);
    }

    /// The pyramid of `key` for the pair at `position`: from the cache, else from `compute`.
    pub(super) fn get(
        &mut self,
        key: &ImageKey,
        position: usize,
        compute: impl FnOnce() -> Result<T>,
    ) -> Result<T> {
        let needed_later = self.uses.get_mut(key).is_some_and(|q| {
            while q.front().is_some_and(|&u| u <= position) {
                q.pop_front();
            }
            !q.is_empty()
        });
        if let Some(planes) = self.held.get(key) {
            self.reused += 1;
            if needed_later {
                return Ok(planes.clone());
            }
            self.held_bytes -= planes.bytes();
            return Ok(self.held.remove(key).unwrap_or_default());
        }
        let planes = match self.pending.remove(key) {
            Some(prefetched) => prefetched?,
            None => {
                let t0 = Instant::now();
                let planes = compute()?;
                self.network_s += t0.elapsed().as_secs_f64();
                planes
            }
        };
        self.computed += 1;
        if needed_later {
            self.held_bytes += planes.bytes();
            self.held.insert(key.clone(), planes.clone());
            while self.held_bytes > self.cap_bytes {
                let next_use = |k: &ImageKey| {
                    self.uses
                        .get(k)
                        .and_then(|q| q.front().copied())
                        .unwrap_or(usize::MAX)
                };
                let Some(farthest) = self.held.keys().max_by_key(|k| next_use(k)).cloned() else {
                    break;
                };
                if let Some(p) = self.held.remove(&farthest) {
                    self.held_bytes -= p.bytes();
                }
            }
        }
        Ok(planes)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;

    fn key(frame: usize) -> ImageKey {
        ("seq".into(), "cam".into(), frame)
    }

    /// Runs the cache over pairs (ref frame, query frame) and returns how often each image was
    /// computed.
    fn computations(pairs: &[(usize, usize)], cap_mib: Option<usize>) -> BTreeMap<usize, usize> {
        let keys: Vec<_> = pairs.iter().map(|&(r, q)| (key(r), key(q))).collect();
        let mut cache = FeatureCache::new(&keys);
        if let Some(c) = cap_mib {
            cache.cap_bytes = c << 20;
        }
        let counts = std::cell::RefCell::new(BTreeMap::new());
        for (position, &(r, q)) in pairs.iter().enumerate() {
            for frame in [r, q] {
                let planes = cache
                    .get(&key(frame), position, || {
                        *counts.borrow_mut().entry(frame).or_insert(0) += 1;
                        // 1 MiB per image.
                        Ok(vec![Planes::new(
                            1,
                            512,
                            512,
                            vec![frame as f32; 512 * 512],
                        )])
                    })
                    .expect("computed");
                assert_eq!(
                    planes[0].data[0], frame as f32,
                    "the pyramid of its own image"
                );
            }
        }
        assert!(cache.held.is_empty(), "nothing is held after its last use");
        counts.into_inner()
    }

    #[test]
    fn each_image_goes_through_the_network_once() {
        // Two reference frames (0, 1), each with three query weathers (10.., 20.., 30..).
        let pairs = [
            (0, 10),
            (0, 20),
            (0, 30),
            (1, 11),
            (1, 21),
            (1, 31),
            (0, 11),
        ];
        let counts = computations(&pairs, None);
        assert!(counts.values().all(|&n| n == 1), "{counts:?}");
        assert_eq!(counts.len(), 8);
        // Room for one image: frames 0 and 11 are both needed again by the last pair, and the
        // farther-ahead one gives way for frame 1's three pairs; the last pair recomputes both.
        let counts = computations(&pairs, Some(1));
        assert_eq!(counts[&0], 2, "{counts:?}");
        assert_eq!(counts[&11], 2, "{counts:?}");
        assert_eq!(counts.values().sum::<usize>(), 10, "{counts:?}");
    }
}
