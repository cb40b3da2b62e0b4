//! Encoded still images (PNG, JPEG, WebP) decoded to rgb8 through FFmpeg's libraries:
//! LeRobot's `image` features, and `sensor_msgs/msg/CompressedImage` channels on read.

use ffmpeg_next as ff;

/// Starts FFmpeg once (idempotent) with its log quiet except for errors.
pub fn init() -> Result<(), String> {
    static INIT: std::sync::OnceLock<Result<(), String>> = std::sync::OnceLock::new();
    INIT.get_or_init(|| {
        ff::init().map_err(|e| format!("cannot initialise FFmpeg: {e}"))?;
        ff::util::log::set_level(ff::util::log::Level::Fatal);
        Ok(())
    })
    .clone()
}

/// Decodes one still image (PNG, JPEG, … as LeRobot stores `image` features in parquet)
/// to rgb8, appending it to `out`.
pub fn decode_image(bytes: &[u8], height: usize, width: usize, out: &mut Vec<u8>) -> Result<(), String> {
    init()?;
    let id = if bytes.starts_with(b"\x89PNG") {
        ff::codec::Id::PNG
    } else if bytes.starts_with(&[0xff, 0xd8]) {
        ff::codec::Id::MJPEG
    } else if bytes.starts_with(b"RIFF") && bytes.get(8..12) == Some(b"WEBP") {
        ff::codec::Id::WEBP
    } else {
        return Err("image bytes are neither PNG, JPEG nor WebP".into());
    };
    let codec = ff::decoder::find(id).ok_or_else(|| format!("this FFmpeg has no {} decoder", id.name()))?;
    let mut dec = ff::codec::context::Context::new_with_codec(codec)
        .decoder()
        .video()
        .map_err(|e| format!("cannot start the {} decoder: {e}", id.name()))?;
    let packet = ff::Packet::copy(bytes);
    dec.send_packet(&packet).map_err(|e| format!("cannot decode image: {e}"))?;
    dec.send_eof().map_err(|e| format!("cannot decode image: {e}"))?;
    let mut frame = ff::frame::Video::empty();
    dec.receive_frame(&mut frame).map_err(|e| format!("cannot decode image: {e}"))?;
    let (w, h) = (frame.width() as usize, frame.height() as usize);
    if (h, w) != (height, width) {
        return Err(format!("image is {h}x{w}, info.json says {height}x{width}"));
    }
    let mut sc = rgb24_scaler(frame.format(), w, h).map_err(|e| format!("cannot convert the image to rgb24: {e}"))?;
    let mut rgb = ff::frame::Video::empty();
    sc.run(&frame, &mut rgb).map_err(|e| format!("cannot convert the image to rgb24: {e}"))?;
    push_rgb_rows(&rgb, w, h, out);
    Ok(())
}

/// A converter from `fmt` frames of w×h to packed rgb24 of the same size.
pub(crate) fn rgb24_scaler(
    fmt: ff::format::Pixel,
    w: usize,
    h: usize,
) -> Result<ff::software::scaling::Context, ff::Error> {
    ff::software::scaling::Context::get(
        fmt,
        w as u32,
        h as u32,
        ff::format::Pixel::RGB24,
        w as u32,
        h as u32,
        ff::software::scaling::Flags::BILINEAR,
    )
}

/// Appends the h rows of w rgb24 pixels of `rgb` to `out`, without the stride's padding.
pub(crate) fn push_rgb_rows(rgb: &ff::frame::Video, w: usize, h: usize, out: &mut Vec<u8>) {
    let stride = rgb.stride(0);
    let data = rgb.data(0);
    for y in 0..h {
        out.extend_from_slice(&data[y * stride..y * stride + w * 3]);
    }
}
