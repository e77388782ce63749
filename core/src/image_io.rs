//! 8-bit sRGB PNG images: atomic writing, and reading that checks the size it expects.

use std::path::Path;

use image::{ImageFormat, RgbImage};

use crate::{Error, Result, atomic};

/// Encodes an RGB image as PNG bytes.
pub fn encode_rgb_png(img: &RgbImage) -> Result<Vec<u8>> {
    let mut bytes = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut bytes), ImageFormat::Png)
        .map_err(|e| Error::Other(format!("PNG encoding failed: {e}")))?;
    Ok(bytes)
}

/// Writes an RGB image as PNG, atomically.
pub fn write_rgb_png(path: &Path, img: &RgbImage) -> Result<()> {
    atomic::write_bytes(path, &encode_rgb_png(img)?)
}

/// Reads an 8-bit RGB PNG; `expected` = `(width, height)` is checked when given.
pub fn read_rgb_png(path: &Path, expected: Option<(u32, u32)>) -> Result<RgbImage> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let img = image::load_from_memory_with_format(&bytes, ImageFormat::Png)
        .map_err(|e| Error::format(path, format!("not a readable PNG: {e}")))?;
    if !matches!(img, image::DynamicImage::ImageRgb8(_)) {
        return Err(Error::format(
            path,
            format!("expected an 8-bit RGB PNG, found {:?}", img.color()),
        ));
    }
    let img = img.to_rgb8();
    check_size(path, img.dimensions(), expected)?;
    Ok(img)
}

/// Fails with a message naming the file when `found` differs from `expected`.
pub fn check_size(path: &Path, found: (u32, u32), expected: Option<(u32, u32)>) -> Result<()> {
    match expected {
        Some(e) if e != found => Err(Error::format(
            path,
            format!("image is {}x{}, expected {}x{}", found.0, found.1, e.0, e.1),
        )),
        _ => Ok(()),
    }
}
