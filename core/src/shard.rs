//! `--shard I/N`: a contiguous slice of the work, for batch schedulers (`generate-benchmark` over
//! (sequence, frame) items, `align-sequences --all` over sequence pairs, `evaluate` over the pairs
//! of a split).

/// A slice `index` of `count` of the work.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}

impl std::str::FromStr for Shard {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        let (i, n) = s
            .split_once('/')
            .ok_or_else(|| format!("shard {s:?} must look like I/N, e.g. 0/4"))?;
        let index = i
            .trim()
            .parse()
            .map_err(|_| format!("shard index {i:?} is not a number"))?;
        let count: usize = n
            .trim()
            .parse()
            .map_err(|_| format!("shard count {n:?} is not a number"))?;
        if count == 0 || index >= count {
            return Err(format!("shard {s:?}: need 0 <= I < N"));
        }
        Ok(Shard { index, count })
    }
}

impl Shard {
    /// The whole work, one shard.
    pub const ALL: Shard = Shard { index: 0, count: 1 };

    /// This shard's slice of `len` items: contiguous, the shards together cover every item once,
    /// their sizes differ by at most one.
    pub fn range(&self, len: usize) -> std::ops::Range<usize> {
        len * self.index / self.count..len * (self.index + 1) / self.count
    }

    /// The folder name of this shard's part of a stage's output: `I-of-N`.
    pub fn folder(&self) -> String {
        format!("{}-of-{}", self.index, self.count)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_cover_every_item_once() {
        for len in [0usize, 1, 5, 17] {
            for count in 1..7 {
                let mut seen = Vec::new();
                for index in 0..count {
                    let r = Shard { index, count }.range(len);
                    assert!(r.len() <= len / count + 1, "{len} {count} {r:?}");
                    seen.extend(r);
                }
                assert_eq!(
                    seen,
                    (0..len).collect::<Vec<_>>(),
                    "{len} items, {count} shards"
                );
            }
        }
        assert!("3/3".parse::<Shard>().is_err());
        assert!("1-3".parse::<Shard>().is_err());
        assert_eq!("1/3".parse::<Shard>(), Ok(Shard { index: 1, count: 3 }));
    }
}
