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
    // The size from the header, before anything is allocated for the pixels.
    let header = image::ImageReader::with_format(std::io::Cursor::new(&bytes), ImageFormat::Png)
        .into_dimensions()
        .map_err(|e| Error::format(path, format!("not a readable PNG: {e}")))?;
    check_size(path, header, expected)?;
    check_limits(path, header)?;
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

/// The largest image side relockit reads, pixels.
pub const MAX_SIDE: u32 = 8192;
/// The most pixels an image relockit reads may have (4096 x 4096).
pub const MAX_PIXELS: u64 = 1 << 24;
/// The smallest image side relockit reads, pixels.
pub const MIN_SIDE: u32 = 8;

/// Refuses an image of `size` beyond [`MAX_SIDE`] or [`MAX_PIXELS`], or under [`MIN_SIDE`]: its
/// feature pyramid or keypoints would not fit in memory, or there is nothing to track.
pub fn check_limits(path: &Path, (w, h): (u32, u32)) -> Result<()> {
    if w > MAX_SIDE || h > MAX_SIDE || u64::from(w) * u64::from(h) > MAX_PIXELS {
        return Err(Error::format(
            path,
            format!(
                "image is {w}x{h}: relockit reads images of at most {MAX_SIDE} pixels a side and {MAX_PIXELS} pixels (4096x4096); scale it down first"
            ),
        ));
    }
    if w < MIN_SIDE || h < MIN_SIDE {
        return Err(Error::format(
            path,
            format!("image is {w}x{h}: relockit needs at least {MIN_SIDE} pixels a side"),
        ));
    }
    Ok(())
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
