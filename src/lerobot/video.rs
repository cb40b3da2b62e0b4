//! Camera streams through FFmpeg's libraries: AV1 (libdav1d), h264, hevc and whatever
//! else the system's libavcodec decodes, frames located by timestamp as LeRobot does.
//!
//! A `VideoCursor` keeps its file open and its decoder warm between episodes, so the
//! episodes packed one after another into a v3.0 file are decoded in a single pass;
//! it seeks only when the next request starts before, or far after, where it stands.

use std::path::{Path, PathBuf};

use ffmpeg_next as ff;

/// Requests further ahead than this are reached by seeking instead of decoding.
const SEEK_AHEAD_S: f64 = 2.0;

pub use crate::format::image::{decode_image, init};
use crate::format::image::{push_rgb_rows, rgb24_scaler};

/// An open video file, positioned somewhere in its stream.
pub struct VideoCursor {
    path: PathBuf,
    input: ff::format::context::Input,
    stream: usize,
    time_base: f64,
    decoder: ff::decoder::Video,
    scaler: Option<ff::software::scaling::Context>,
    /// The last decoded frame not yet handed out (its time, the frame).
    pending: Option<(f64, ff::frame::Video)>,
    /// Time of the last frame handed out or skipped.
    position: f64,
    sent_eof: bool,
    /// Codec name (`av1`, `h264`, …), for messages and metadata.
    pub codec: String,
    /// Frames decoded so far (handed out or skipped).
    pub frames_decoded: u64,
}

impl VideoCursor {
    pub fn open(path: &Path, threads: usize) -> Result<VideoCursor, String> {
        init()?;
        let input = ff::format::input(&path).map_err(|e| format!("cannot open as video: {e}"))?;
        let st = input.streams().best(ff::media::Type::Video).ok_or("holds no video stream")?;
        let stream = st.index();
        let time_base = f64::from(st.time_base());
        let mut ctx = ff::codec::context::Context::from_parameters(st.parameters())
            .map_err(|e| format!("unreadable codec parameters: {e}"))?;
        ctx.set_threading(ff::codec::threading::Config {
            kind: ff::codec::threading::Type::Frame,
            count: threads,
            ..Default::default()
        });
        let codec = ctx.id().name().to_string();
        let decoder =
            ctx.decoder().video().map_err(|e| format!("no decoder for its {codec} stream in this FFmpeg: {e}"))?;
        Ok(VideoCursor {
            path: path.to_path_buf(),
            input,
            stream,
            time_base,
            decoder,
            scaler: None,
            pending: None,
            position: f64::NEG_INFINITY,
            sent_eof: false,
            codec,
            frames_decoded: 0,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn seek(&mut self, t: f64) -> Result<(), String> {
        let ts = (t * 1e6).floor() as i64; // AV_TIME_BASE units, any stream
        self.input.seek(ts, ..ts).map_err(|e| format!("cannot seek to {t:.3} s: {e}"))?;
        self.decoder.flush();
        self.pending = None;
        self.sent_eof = false;
        self.position = f64::NEG_INFINITY;
        Ok(())
    }

    /// The next frame in presentation order, `None` at the end of the stream.
    fn next_frame(&mut self) -> Result<Option<(f64, ff::frame::Video)>, String> {
        if let Some(p) = self.pending.take() {
            return Ok(Some(p));
        }
        let mut frame = ff::frame::Video::empty();
        loop {
            match self.decoder.receive_frame(&mut frame) {
                Ok(()) => {
                    let ts = frame.timestamp().or(frame.pts()).ok_or("decoded a frame without a timestamp")?;
                    self.frames_decoded += 1;
                    return Ok(Some((ts as f64 * self.time_base, frame)));
                }
                Err(ff::Error::Eof) => return Ok(None),
                Err(ff::Error::Other { errno }) if errno == ff::util::error::EAGAIN => {}
                Err(e) => return Err(format!("cannot decode: {e}")),
            }
            if self.sent_eof {
                return Ok(None);
            }
            // Feed the decoder the next packet of our stream.
            loop {
                let mut packet = ff::Packet::empty();
                match packet.read(&mut self.input) {
                    Ok(()) if packet.stream() == self.stream => {
                        self.decoder.send_packet(&packet).map_err(|e| format!("cannot decode: {e}"))?;
                        break;
                    }
                    Ok(()) => {}
                    Err(ff::Error::Eof) => {
                        self.decoder.send_eof().map_err(|e| format!("cannot decode: {e}"))?;
                        self.sent_eof = true;
                        break;
                    }
                    Err(e) => return Err(format!("cannot read: {e}")),
                }
            }
        }
    }

    /// Appends to `out` the frames at `times` (seconds, ascending), as rgb8 (H, W, 3) in
    /// source orientation: for each time, the frame whose timestamp is within `tol` of
    /// it (LeRobot's rule). Errors name the first time that has no frame.
    pub fn read_frames(
        &mut self,
        times: &[f64],
        tol: f64,
        height: usize,
        width: usize,
        out: &mut Vec<u8>,
    ) -> Result<(), String> {
        let Some(&first) = times.first() else { return Ok(()) };
        if let Some(w) = times.windows(2).find(|w| w[1] < w[0]) {
            return Err(format!("timestamps go backwards ({} after {})", w[1], w[0]));
        }
        let behind = self.pending.as_ref().map_or(self.position, |p| p.0) > first + tol;
        if behind || first > self.position + SEEK_AHEAD_S {
            self.seek(first)?;
        }
        out.reserve(times.len() * height * width * 3);
        let mut last_seen: Option<f64> = None;
        for &t in times {
            loop {
                let Some((ft, frame)) = self.next_frame()? else {
                    let end = last_seen.map_or("has no frame at all".to_string(), |s| format!("ends at {s:.4} s"));
                    return Err(format!("video {end}, shorter than the episode (needs a frame at {t:.4} s)"));
                };
                if ft < t - tol {
                    self.position = ft;
                    last_seen = Some(ft);
                    continue; // before the wanted time: skip
                }
                if ft > t + tol {
                    self.pending = Some((ft, frame));
                    let prev = last_seen.map_or("none".to_string(), |s| format!("{s:.4} s"));
                    return Err(format!(
                        "no frame within {tol} s of {t:.4} s (nearest: {prev} before, {ft:.4} s after)"
                    ));
                }
                self.push_rgb(&frame, height, width, out)?;
                self.position = ft;
                last_seen = Some(ft);
                // The same frame may serve a repeated time.
                self.pending = Some((ft, frame));
                break;
            }
        }
        // What stays pending is the frame just handed out; drop it so the next request
        // starts after it.
        if let Some((ft, _)) = &self.pending {
            if Some(*ft) == last_seen {
                self.pending = None;
            }
        }
        Ok(())
    }

    fn push_rgb(
        &mut self,
        frame: &ff::frame::Video,
        height: usize,
        width: usize,
        out: &mut Vec<u8>,
    ) -> Result<(), String> {
        let (w, h) = (frame.width() as usize, frame.height() as usize);
        if (h, w) != (height, width) {
            return Err(format!("frames are {h}x{w}, info.json says {height}x{width}"));
        }
        let fmt = frame.format();
        let stale = self
            .scaler
            .as_ref()
            .is_none_or(|s| s.input().format != fmt || s.input().width as usize != w || s.input().height as usize != h);
        if stale {
            self.scaler =
                Some(rgb24_scaler(fmt, w, h).map_err(|e| format!("cannot convert {fmt:?} frames to rgb24: {e}"))?);
        }
        let mut rgb = ff::frame::Video::empty();
        let scaler = self.scaler.as_mut().ok_or("no scaler")?;
        scaler.run(frame, &mut rgb).map_err(|e| format!("cannot convert a frame to rgb24: {e}"))?;
        push_rgb_rows(&rgb, w, h, out);
        Ok(())
    }
}
