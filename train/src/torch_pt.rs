//! The tensors of a PyTorch state dict saved with `torch.save` (the zip format of PyTorch >= 1.6),
//! read without Python: a pretrained model shipped in a registry package (`xfeat.rs`) loads from
//! its file as it is.
//!
//! The archive is an uncompressed zip holding `<name>/data.pkl` (a pickle of the state dict
//! whose tensors refer to storages by key) and one `<name>/data/<key>` file of little-endian
//! values per storage. The pickle is run on a small stack machine that knows the opcodes
//! `torch.save` writes (protocol 2) and the three callables a state dict uses
//! (`collections.OrderedDict`, `torch._utils._rebuild_tensor_v2` and the storage types); anything
//! else is an error naming the file and the opcode or callable.

use std::collections::BTreeMap;
use std::path::Path;

use crate::{Error, Result};

/// A tensor's shape and its values in C order, as f32.
#[derive(Clone, Debug, PartialEq)]
pub struct Tensor {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

/// The file entries of an uncompressed zip archive: name and contents.
fn zip_entries(bytes: &[u8]) -> std::result::Result<BTreeMap<String, &[u8]>, String> {
    let u16_at = |o: usize| -> std::result::Result<usize, String> {
        bytes
            .get(o..o + 2)
            .map(|b| usize::from(u16::from_le_bytes([b[0], b[1]])))
            .ok_or_else(|| "truncated zip".to_string())
    };
    let u32_at = |o: usize| -> std::result::Result<usize, String> {
        bytes
            .get(o..o + 4)
            .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize)
            .ok_or_else(|| "truncated zip".to_string())
    };
    // The end-of-central-directory record: the last signature within its 22 bytes plus a comment
    // of at most 65535 bytes.
    let lo = bytes.len().saturating_sub(22 + 65535);
    let eocd = (lo..bytes.len().saturating_sub(21))
        .rev()
        .find(|&o| bytes[o..o + 4] == [0x50, 0x4b, 0x05, 0x06])
        .ok_or("not a zip archive (no end-of-central-directory record)")?;
    let count = u16_at(eocd + 10)?;
    let mut at = u32_at(eocd + 16)?;
    if at == 0xffff_ffff || count == 0xffff {
        return Err("a zip64 archive (larger than 4 GiB) is not supported".into());
    }
    let mut out = BTreeMap::new();
    for _ in 0..count {
        if bytes.get(at..at + 4) != Some(&[0x50, 0x4b, 0x01, 0x02][..]) {
            return Err(format!("bad central-directory entry at byte {at}"));
        }
        let method = u16_at(at + 10)?;
        let size = u32_at(at + 20)?;
        let (name_len, extra_len, comment_len) =
            (u16_at(at + 28)?, u16_at(at + 30)?, u16_at(at + 32)?);
        let local = u32_at(at + 42)?;
        let name = String::from_utf8_lossy(
            bytes
                .get(at + 46..at + 46 + name_len)
                .ok_or("truncated zip")?,
        )
        .into_owned();
        if method != 0 {
            return Err(format!(
                "entry {name} is compressed (method {method}); torch.save writes stored entries"
            ));
        }
        if bytes.get(local..local + 4) != Some(&[0x50, 0x4b, 0x03, 0x04][..]) {
            return Err(format!("entry {name}: bad local header"));
        }
        let start = local + 30 + u16_at(local + 26)? + u16_at(local + 28)?;
        let data = bytes
            .get(start..start + size)
            .ok_or_else(|| format!("entry {name}: truncated"))?;
        out.insert(name, data);
        at += 46 + name_len + extra_len + comment_len;
    }
    Ok(out)
}

/// A storage's element type.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Dtype {
    F32,
    F64,
    I64,
}

/// The values the state dict's pickle is made of.
#[derive(Clone, Debug, PartialEq)]
enum Value {
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
    Tuple(Vec<Value>),
    List(Vec<Value>),
    Dict(Vec<(Value, Value)>),
    Global(String),
    Storage {
        key: String,
        dtype: Dtype,
    },
    Tensor {
        key: String,
        dtype: Dtype,
        offset: usize,
        shape: Vec<usize>,
        stride: Vec<usize>,
    },
    /// Anything else a callable made (e.g. the backward hooks' `OrderedDict` in a tensor's
    /// arguments is a `Dict`; this is for objects the loader has no use for).
    Opaque(String),
    Mark,
}

fn usize_tuple(v: &Value, what: &str) -> std::result::Result<Vec<usize>, String> {
    match v {
        Value::Tuple(t) => t
            .iter()
            .map(|x| match x {
                Value::Int(i) if *i >= 0 => Ok(*i as usize),
                _ => Err(format!("{what}: {x:?} is not a size")),
            })
            .collect(),
        _ => Err(format!("{what}: {v:?} is not a tuple")),
    }
}

/// `callable(args)` for the callables of a state dict.
fn reduce(callable: Value, args: Value) -> std::result::Result<Value, String> {
    let Value::Global(name) = callable else {
        return Err(format!("REDUCE on {callable:?}"));
    };
    let Value::Tuple(args) = args else {
        return Err(format!("{name}: arguments {args:?} are not a tuple"));
    };
    match name.as_str() {
        "collections OrderedDict" => Ok(Value::Dict(Vec::new())),
        "torch._utils _rebuild_tensor_v2" => {
            let [
                Value::Storage { key, dtype },
                Value::Int(offset),
                size,
                stride,
                ..,
            ] = &args[..]
            else {
                return Err(format!("{name}: unexpected arguments {args:?}"));
            };
            Ok(Value::Tensor {
                key: key.clone(),
                dtype: *dtype,
                offset: *offset as usize,
                shape: usize_tuple(size, "tensor size")?,
                stride: usize_tuple(stride, "tensor stride")?,
            })
        }
        other => Ok(Value::Opaque(other.to_string())),
    }
}

/// The storage a persistent id `('storage', type, key, location, numel)` names.
fn persistent(pid: Value) -> std::result::Result<Value, String> {
    let Value::Tuple(t) = &pid else {
        return Err(format!("persistent id {pid:?}"));
    };
    match &t[..] {
        [Value::Str(kind), Value::Global(ty), Value::Str(key), ..] if kind == "storage" => {
            let dtype = match ty.as_str() {
                "torch FloatStorage" => Dtype::F32,
                "torch DoubleStorage" => Dtype::F64,
                "torch LongStorage" => Dtype::I64,
                other => return Err(format!("storage type {other} is not supported")),
            };
            Ok(Value::Storage {
                key: key.clone(),
                dtype,
            })
        }
        _ => Err(format!("persistent id {pid:?}")),
    }
}

/// Runs the pickle `p` and returns the object it builds.
fn unpickle(p: &[u8]) -> std::result::Result<Value, String> {
    let mut stack: Vec<Value> = Vec::new();
    let mut memo: BTreeMap<usize, Value> = BTreeMap::new();
    let mut i = 0;
    let take = |i: &mut usize, n: usize| -> std::result::Result<&[u8], String> {
        let s = p.get(*i..*i + n).ok_or("truncated pickle")?;
        *i += n;
        Ok(s)
    };
    let le = |b: &[u8]| {
        b.iter()
            .rev()
            .fold(0usize, |a, &x| (a << 8) | usize::from(x))
    };
    let pop = |stack: &mut Vec<Value>| {
        stack
            .pop()
            .ok_or_else(|| "pickle stack underflow".to_string())
    };
    let pop_mark = |stack: &mut Vec<Value>| -> std::result::Result<Vec<Value>, String> {
        let m = stack
            .iter()
            .rposition(|v| *v == Value::Mark)
            .ok_or("no MARK on the pickle stack")?;
        let items = stack.split_off(m + 1);
        stack.pop();
        Ok(items)
    };
    loop {
        let op = *p.get(i).ok_or("pickle ends without STOP")?;
        i += 1;
        match op {
            0x80 => i += 1, // PROTO
            0x95 => i += 8, // FRAME
            b'.' => return pop(&mut stack),
            b'(' => stack.push(Value::Mark),
            b')' => stack.push(Value::Tuple(Vec::new())),
            b'}' => stack.push(Value::Dict(Vec::new())),
            b']' => stack.push(Value::List(Vec::new())),
            b'N' => stack.push(Value::None),
            0x88 => stack.push(Value::Bool(true)),
            0x89 => stack.push(Value::Bool(false)),
            b'K' => stack.push(Value::Int(le(take(&mut i, 1)?) as i64)),
            b'M' => stack.push(Value::Int(le(take(&mut i, 2)?) as i64)),
            b'J' => {
                let b = take(&mut i, 4)?;
                stack.push(Value::Int(i64::from(i32::from_le_bytes([
                    b[0], b[1], b[2], b[3],
                ]))));
            }
            0x8a => {
                // LONG1: a little-endian two's-complement integer of n bytes.
                let n = le(take(&mut i, 1)?);
                let b = take(&mut i, n)?;
                if n > 8 {
                    return Err("an integer of more than 64 bits".into());
                }
                let mut v = 0i64;
                for (k, &x) in b.iter().enumerate() {
                    v |= i64::from(x) << (8 * k);
                }
                if n > 0 && n < 8 && b[n - 1] & 0x80 != 0 {
                    v -= 1i64 << (8 * n);
                }
                stack.push(Value::Int(v));
            }
            b'G' => {
                let b = take(&mut i, 8)?;
                let mut a = [0u8; 8];
                a.copy_from_slice(b);
                stack.push(Value::Float(f64::from_be_bytes(a)));
            }
            b'X' | 0x8c => {
                let n = if op == b'X' {
                    le(take(&mut i, 4)?)
                } else {
                    le(take(&mut i, 1)?)
                };
                let s = take(&mut i, n)?;
                stack.push(Value::Str(String::from_utf8_lossy(s).into_owned()));
            }
            b'c' => {
                let line = |i: &mut usize| -> std::result::Result<String, String> {
                    let rest = p.get(*i..).ok_or("truncated pickle")?;
                    let n = rest
                        .iter()
                        .position(|&b| b == b'\n')
                        .ok_or("truncated GLOBAL")?;
                    *i += n + 1;
                    Ok(String::from_utf8_lossy(&rest[..n]).into_owned())
                };
                let module = line(&mut i)?;
                let name = line(&mut i)?;
                stack.push(Value::Global(format!("{module} {name}")));
            }
            b'q' => {
                let k = le(take(&mut i, 1)?);
                memo.insert(k, stack.last().cloned().ok_or("BINPUT on an empty stack")?);
            }
            b'r' => {
                let k = le(take(&mut i, 4)?);
                memo.insert(
                    k,
                    stack
                        .last()
                        .cloned()
                        .ok_or("LONG_BINPUT on an empty stack")?,
                );
            }
            0x94 => {
                let k = memo.len();
                memo.insert(k, stack.last().cloned().ok_or("MEMOIZE on an empty stack")?);
            }
            b'h' | b'j' => {
                let k = le(take(&mut i, if op == b'h' { 1 } else { 4 })?);
                stack.push(
                    memo.get(&k)
                        .cloned()
                        .ok_or(format!("memo {k} is not set"))?,
                );
            }
            b't' => {
                let items = pop_mark(&mut stack)?;
                stack.push(Value::Tuple(items));
            }
            0x85..=0x87 => {
                let n = usize::from(op - 0x84);
                if stack.len() < n {
                    return Err("pickle stack underflow".into());
                }
                let items = stack.split_off(stack.len() - n);
                stack.push(Value::Tuple(items));
            }
            b'Q' => {
                let pid = pop(&mut stack)?;
                stack.push(persistent(pid)?);
            }
            b'R' => {
                let args = pop(&mut stack)?;
                let callable = pop(&mut stack)?;
                stack.push(reduce(callable, args)?);
            }
            b'b' => {
                // BUILD: the state of an object (a state dict's `_metadata`); not needed.
                pop(&mut stack)?;
            }
            b's' | b'u' => {
                let items = if op == b's' {
                    let v = pop(&mut stack)?;
                    let k = pop(&mut stack)?;
                    vec![k, v]
                } else {
                    pop_mark(&mut stack)?
                };
                let Some(Value::Dict(d)) = stack.last_mut() else {
                    return Err("SETITEM(S) on something that is not a dict".into());
                };
                let mut it = items.into_iter();
                while let (Some(k), Some(v)) = (it.next(), it.next()) {
                    d.push((k, v));
                }
            }
            b'a' | b'e' => {
                let items = if op == b'a' {
                    vec![pop(&mut stack)?]
                } else {
                    pop_mark(&mut stack)?
                };
                let Some(Value::List(l)) = stack.last_mut() else {
                    return Err("APPEND(S) on something that is not a list".into());
                };
                l.extend(items);
            }
            other => return Err(format!("pickle opcode 0x{other:02x} is not supported")),
        }
    }
}

/// The tensors of the state dict in `path` (a `torch.save` file), by name.
pub fn read_state_dict(path: &Path) -> Result<BTreeMap<String, Tensor>> {
    let err = |message: String| Error::Checkpoint {
        path: path.display().to_string(),
        message,
    };
    let bytes = std::fs::read(path).map_err(|e| err(e.to_string()))?;
    let entries = zip_entries(&bytes).map_err(err)?;
    let (pkl_name, pkl) = entries
        .iter()
        .find(|(n, _)| n.ends_with("/data.pkl"))
        .ok_or_else(|| err("no data.pkl in the archive (not a torch.save file)".into()))?;
    let prefix = &pkl_name[..pkl_name.len() - "data.pkl".len()];
    let root = unpickle(pkl).map_err(|e| err(format!("data.pkl: {e}")))?;
    let Value::Dict(items) = root else {
        return Err(err(format!("data.pkl holds {root:?}, not a state dict")));
    };
    let mut out = BTreeMap::new();
    for (k, v) in items {
        let Value::Str(name) = k else {
            return Err(err(format!("a state-dict key {k:?} is not a string")));
        };
        let Value::Tensor {
            key,
            dtype,
            offset,
            shape,
            stride,
        } = v
        else {
            continue;
        };
        let numel: usize = shape.iter().product();
        // Contiguous C-order strides (any stride on a dimension of size 1).
        let mut expect = 1;
        for (d, s) in shape.iter().zip(&stride).rev() {
            if *d != 1 && *s != expect {
                return Err(err(format!(
                    "tensor {name}: strides {stride:?} of shape {shape:?} are not contiguous"
                )));
            }
            expect *= d;
        }
        let file = format!("{prefix}data/{key}");
        let raw = entries
            .get(&file)
            .ok_or_else(|| err(format!("tensor {name}: no storage {file}")))?;
        let width = if dtype == Dtype::F32 { 4 } else { 8 };
        let bytes = raw
            .get(offset * width..(offset + numel) * width)
            .ok_or_else(|| {
                err(format!(
                    "tensor {name}: storage {file} holds {} bytes, the tensor needs {}",
                    raw.len(),
                    (offset + numel) * width
                ))
            })?;
        let data = bytes
            .chunks_exact(width)
            .map(|c| match dtype {
                Dtype::F32 => f32::from_le_bytes([c[0], c[1], c[2], c[3]]),
                Dtype::F64 => {
                    f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]) as f32
                }
                Dtype::I64 => {
                    i64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]) as f32
                }
            })
            .collect();
        out.insert(name, Tensor { shape, data });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An uncompressed zip of `files`, laid out as `torch.save` (and any zip writer) does.
    pub(crate) fn stored_zip(files: &[(&str, &[u8])]) -> Vec<u8> {
        let mut out = Vec::new();
        let mut central = Vec::new();
        for (name, data) in files {
            let local = out.len() as u32;
            let crc = 0u32; // not checked by the reader
            let head = |sig: [u8; 4], v: &mut Vec<u8>| v.extend_from_slice(&sig);
            head([0x50, 0x4b, 0x03, 0x04], &mut out);
            out.extend_from_slice(&[20, 0, 0, 0, 0, 0, 0, 0, 0, 0]);
            out.extend_from_slice(&crc.to_le_bytes());
            out.extend_from_slice(&(data.len() as u32).to_le_bytes());
            out.extend_from_slice(&(data.len() as u32).to_le_bytes());
            out.extend_from_slice(&(name.len() as u16).to_le_bytes());
            out.extend_from_slice(&0u16.to_le_bytes());
            out.extend_from_slice(name.as_bytes());
            out.extend_from_slice(data);
            head([0x50, 0x4b, 0x01, 0x02], &mut central);
            central.extend_from_slice(&[20, 0, 20, 0, 0, 0, 0, 0, 0, 0, 0, 0]);
            central.extend_from_slice(&crc.to_le_bytes());
            central.extend_from_slice(&(data.len() as u32).to_le_bytes());
            central.extend_from_slice(&(data.len() as u32).to_le_bytes());
            central.extend_from_slice(&(name.len() as u16).to_le_bytes());
            central.extend_from_slice(&[0; 12]);
            central.extend_from_slice(&local.to_le_bytes());
            central.extend_from_slice(name.as_bytes());
        }
        let at = out.len() as u32;
        let n = files.len() as u16;
        out.extend_from_slice(&central);
        out.extend_from_slice(&[0x50, 0x4b, 0x05, 0x06, 0, 0, 0, 0]);
        out.extend_from_slice(&n.to_le_bytes());
        out.extend_from_slice(&n.to_le_bytes());
        out.extend_from_slice(&(central.len() as u32).to_le_bytes());
        out.extend_from_slice(&at.to_le_bytes());
        out.extend_from_slice(&0u16.to_le_bytes());
        out
    }

    /// The pickle `torch.save({'a.weight': <2x3 float>, 'n': <long scalar>})` writes (protocol 2;
    /// opcodes as in a real state dict: memo puts and gets, TUPLE/TUPLE1, BINPERSID, REDUCE).
    fn state_dict_pickle() -> Vec<u8> {
        let mut p = vec![0x80, 2];
        p.extend_from_slice(b"ccollections\nOrderedDict\nq\x00)Rq\x01(");
        let unicode = |p: &mut Vec<u8>, s: &str| {
            p.push(b'X');
            p.extend_from_slice(&(s.len() as u32).to_le_bytes());
            p.extend_from_slice(s.as_bytes());
        };
        unicode(&mut p, "a.weight");
        p.extend_from_slice(b"ctorch._utils\n_rebuild_tensor_v2\nq\x02((");
        unicode(&mut p, "storage");
        p.extend_from_slice(b"q\x03ctorch\nFloatStorage\nq\x04");
        unicode(&mut p, "0");
        unicode(&mut p, "cpu");
        // numel 7: the tensor starts one element in (offset 1).
        p.extend_from_slice(
            b"K\x07tQK\x01K\x02K\x03\x86K\x03K\x01\x86\x89ccollections\nOrderedDict\n)Rtq\x05R",
        );
        unicode(&mut p, "n");
        p.extend_from_slice(b"h\x02((h\x03ctorch\nLongStorage\n");
        unicode(&mut p, "1");
        unicode(&mut p, "cpu");
        p.extend_from_slice(b"K\x01tQK\x00))\x89h\x00)RtRu}b.");
        p
    }

    #[test]
    fn a_state_dict_is_read_with_offsets_shapes_and_dtypes() {
        let floats: Vec<u8> = (0..7)
            .flat_map(|i| (i as f32 * 0.5).to_le_bytes())
            .collect();
        let long = 42i64.to_le_bytes();
        let zip = stored_zip(&[
            ("m/data.pkl", &state_dict_pickle()),
            ("m/data/0", &floats),
            ("m/data/1", &long),
            ("m/version", b"3\n"),
        ]);
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("m.pt");
        std::fs::write(&path, &zip).expect("write");
        let sd = read_state_dict(&path).expect("read");
        assert_eq!(sd.len(), 2);
        assert_eq!(sd["a.weight"].shape, vec![2, 3]);
        assert_eq!(sd["a.weight"].data, vec![0.5, 1.0, 1.5, 2.0, 2.5, 3.0]);
        assert_eq!(sd["n"].shape, Vec::<usize>::new());
        assert_eq!(sd["n"].data, vec![42.0]);
    }

    #[test]
    fn bad_archives_are_errors_naming_the_file() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("bad.pt");
        for (bytes, want) in [
            (b"not a zip at all".to_vec(), "not a zip archive"),
            (stored_zip(&[("m/version", b"3")]), "no data.pkl"),
            (
                stored_zip(&[("m/data.pkl", &state_dict_pickle())]),
                "no storage m/data/0",
            ),
            (
                stored_zip(&[("m/data.pkl", b"\x80\x02\xff")]),
                "opcode 0xff",
            ),
        ] {
            std::fs::write(&path, &bytes).expect("write");
            let e = read_state_dict(&path).expect_err("must fail").to_string();
            assert!(e.contains("bad.pt") && e.contains(want), "{e}");
        }
    }
}
