//! The front camera: `<clip>.<camera>.mp4` inside the chunk zip, decoded with FFmpeg
//! (`ffmpeg-next` over Debian's libav*, behind the crate's `ffmpeg` feature), and its `<clip>.<camera>.timestamps.parquet` (int64
//! `timestamp`, each frame's end of exposure, µs).
//!
//! The image of a sample is the last frame whose timestamp is ≤ t0 (the devkit's
//! `searchsorted(side="right") − 1`). Zips are stored uncompressed, so FFmpeg reads the member in
//! place through its `subfile` protocol (no copy); a deflated member is extracted to a temporary
//! file first. Frames are found by presentation time (frame index = (pts − start) / frame
//! duration, as the devkit's `SeekVideoReader`), after a seek to the key frame before the target
//! when it is more than two seconds ahead of the decoder.

use std::io::Read;
use std::path::{Path, PathBuf};

/// An RGB8 image, rows packed.
#[derive(Clone, Debug, PartialEq)]
pub struct RgbImage {
    pub width: u32,
    pub height: u32,
    pub data: Vec<u8>,
}

impl RgbImage {
    pub fn pixel(&self, x: u32, y: u32) -> [u8; 3] {
        let i = ((y * self.width + x) * 3) as usize;
        [self.data[i], self.data[i + 1], self.data[i + 2]]
    }

    pub fn encode_png(&self) -> Vec<u8> {
        let mut out = Vec::new();
        let mut enc = png::Encoder::new(&mut out, self.width, self.height);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header().expect("PNG header into memory");
        w.write_image_data(&self.data).expect("PNG data into memory");
        w.finish().expect("PNG end into memory");
        out
    }

    /// Mean Rec. 601 luma in 0..=255.
    pub fn mean_luma(&self) -> f64 {
        let n = (self.width * self.height) as f64;
        self.data.chunks_exact(3).map(|p| 0.299 * p[0] as f64 + 0.587 * p[1] as f64 + 0.114 * p[2] as f64).sum::<f64>()
            / n.max(1.0)
    }
}

/// The output width of stored images: `0` keeps the decoded frame; otherwise the frame is scaled
/// (area filter) to this width, the height following the aspect ratio (rounded to even).
pub fn output_size(src_w: u32, src_h: u32, width: u32) -> (u32, u32) {
    if width == 0 || width >= src_w {
        return (src_w, src_h);
    }
    let h = ((src_h as f64 * width as f64 / src_w as f64 / 2.0).round() as u32 * 2).max(2);
    (width, h)
}

/// The index of the last frame with timestamp ≤ `t_us`.
pub fn frame_at_or_before(timestamps_us: &[i64], t_us: i64) -> Option<usize> {
    timestamps_us.partition_point(|&t| t <= t_us).checked_sub(1)
}

/// A video FFmpeg can open: a `subfile` view into a stored zip member, or an extracted file.
pub struct VideoSource {
    pub url: String,
    pub name: String,
    temp: Option<PathBuf>,
}

impl Drop for VideoSource {
    fn drop(&mut self) {
        if let Some(p) = &self.temp {
            let _ = std::fs::remove_file(p);
        }
    }
}

impl VideoSource {
    /// `member` of the zip at `zip_path`; `temp_dir` receives an extracted copy if the member is
    /// compressed.
    pub fn from_zip(zip_path: &Path, member: &str, temp_dir: &Path) -> Result<Self, String> {
        let name = format!("{}!{member}", zip_path.display());
        let file = std::fs::File::open(zip_path).map_err(|e| format!("{}: {e}", zip_path.display()))?;
        let mut archive =
            zip::ZipArchive::new(file).map_err(|e| format!("{}: not a readable zip: {e}", zip_path.display()))?;
        let mut entry = archive.by_name(member).map_err(|e| format!("{name}: {e}"))?;
        if entry.compression() == zip::CompressionMethod::Stored {
            let start = entry.data_start();
            let end = start + entry.size();
            let path = zip_path.canonicalize().map_err(|e| format!("{}: {e}", zip_path.display()))?;
            return Ok(Self {
                url: format!("subfile,,start,{start},end,{end},,:{}", path.display()),
                name,
                temp: None,
            });
        }
        std::fs::create_dir_all(temp_dir).map_err(|e| format!("{}: {e}", temp_dir.display()))?;
        let unique = format!(
            "{}-{}-{}.mp4",
            std::process::id(),
            pidrive_core::fnv1a(name.as_bytes()),
            std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0)
        );
        let temp = temp_dir.join(unique);
        let mut bytes = Vec::with_capacity(entry.size() as usize);
        entry.read_to_end(&mut bytes).map_err(|e| format!("{name}: corrupt member: {e}"))?;
        std::fs::write(&temp, &bytes).map_err(|e| format!("{}: {e}", temp.display()))?;
        Ok(Self { url: temp.display().to_string(), name, temp: Some(temp) })
    }

    /// A plain file.
    pub fn from_path(path: &Path) -> Self {
        Self { url: path.display().to_string(), name: path.display().to_string(), temp: None }
    }
}

/// Whether this build can decode video (the crate's `ffmpeg` feature).
pub const DECODER_AVAILABLE: bool = cfg!(feature = "ffmpeg");

/// What a build without the `ffmpeg` feature says when asked to decode video.
pub const NO_DECODER: &str = "this build of pidrive has no video decoder: the PhysicalAI-AV importer needs the \
`ffmpeg` feature. Install FFmpeg's libraries (Debian: apt-get install pkg-config clang libclang-dev \
libavcodec-dev libavformat-dev libavutil-dev libswscale-dev libavdevice-dev libavfilter-dev) and build with \
`cargo build --release -p pidrive --features pidrive/ffmpeg`";

/// Fails with `NO_DECODER` unless this build decodes video.
pub fn require_decoder() -> Result<(), String> {
    if DECODER_AVAILABLE { Ok(()) } else { Err(NO_DECODER.to_string()) }
}

#[cfg(feature = "ffmpeg")]
pub use decode::decode_frames;

/// Without the `ffmpeg` feature: every call fails with `NO_DECODER`.
#[cfg(not(feature = "ffmpeg"))]
pub fn decode_frames(
    _source: &VideoSource,
    _indices: &[usize],
    _width: u32,
    _threads: usize,
) -> Result<(Vec<RgbImage>, (u32, u32)), String> {
    Err(NO_DECODER.to_string())
}

#[cfg(feature = "ffmpeg")]
mod decode {
    use super::{RgbImage, VideoSource, output_size};
    use ffmpeg_next as ffmpeg;
    use std::sync::Once;

    fn init() {
        static INIT: Once = Once::new();
        INIT.call_once(|| {
            ffmpeg::init().expect("libav initialises");
            // The progress bar owns the terminal; decoding problems come back as errors.
            ffmpeg::util::log::set_level(ffmpeg::util::log::Level::Fatal);
        });
    }

    struct Decoding {
        input: ffmpeg::format::context::Input,
        decoder: ffmpeg::decoder::Video,
        stream: usize,
        start_pts: i64,
        /// Stream time base in seconds.
        time_base_s: f64,
        frame_pts: f64,
        fps: f64,
        eof_sent: bool,
        last: Option<usize>,
    }

    impl Decoding {
        fn next_frame(&mut self, frame: &mut ffmpeg::frame::Video) -> Result<Option<usize>, String> {
            loop {
                if self.decoder.receive_frame(frame).is_ok() {
                    let pts = frame.timestamp().or(frame.pts()).unwrap_or(self.start_pts);
                    let idx = ((pts - self.start_pts) as f64 / self.frame_pts).round().max(0.0) as usize;
                    self.last = Some(idx);
                    return Ok(Some(idx));
                }
                if self.eof_sent {
                    return Ok(None);
                }
                let mut packet = ffmpeg::Packet::empty();
                match packet.read(&mut self.input) {
                    Ok(()) => {
                        if packet.stream() == self.stream {
                            self.decoder.send_packet(&packet).map_err(|e| format!("corrupt video packet: {e}"))?;
                        }
                    }
                    Err(ffmpeg::Error::Eof) => {
                        self.decoder.send_eof().map_err(|e| format!("decoder: {e}"))?;
                        self.eof_sent = true;
                    }
                    Err(e) => return Err(format!("reading the video: {e}")),
                }
            }
        }

        fn seek_to(&mut self, index: usize) -> Result<(), String> {
            let t_s = self.start_pts as f64 * self.time_base_s + index as f64 / self.fps;
            let ts = (t_s * 1e6).floor() as i64;
            self.input.seek(ts, ..ts + 1).map_err(|e| format!("seek to frame {index}: {e}"))?;
            self.decoder.flush();
            self.eof_sent = false;
            self.last = None;
            Ok(())
        }
    }

    /// Decodes the frames `indices` (any order, duplicates allowed), scaled to `width` (see
    /// `output_size`), with `threads` decoder threads. Returns them in the order asked, and the
    /// decoded (unscaled) frame size.
    pub fn decode_frames(
        source: &VideoSource,
        indices: &[usize],
        width: u32,
        threads: usize,
    ) -> Result<(Vec<RgbImage>, (u32, u32)), String> {
        init();
        let input = ffmpeg::format::input(&source.url).map_err(|e| format!("not a readable video: {e}"))?;
        let st = input.streams().best(ffmpeg::media::Type::Video).ok_or("no video stream")?;
        let stream = st.index();
        let tb = st.time_base();
        let time_base_s = tb.numerator() as f64 / tb.denominator() as f64;
        let mut rate = st.avg_frame_rate();
        if rate.numerator() == 0 {
            rate = st.rate();
        }
        if rate.numerator() == 0 || tb.numerator() == 0 {
            return Err("video stream has no frame rate".into());
        }
        let fps = rate.numerator() as f64 / rate.denominator() as f64;
        let start_pts = if st.start_time() == ffmpeg::ffi::AV_NOPTS_VALUE { 0 } else { st.start_time() };
        let mut ctx =
            ffmpeg::codec::context::Context::from_parameters(st.parameters()).map_err(|e| format!("codec: {e}"))?;
        ctx.set_threading(ffmpeg::codec::threading::Config {
            kind: ffmpeg::codec::threading::Type::Frame,
            count: threads.max(1),
            ..Default::default()
        });
        let decoder = ctx.decoder().video().map_err(|e| format!("no decoder for the video stream: {e}"))?;
        let mut d = Decoding {
            input,
            decoder,
            stream,
            start_pts,
            time_base_s,
            frame_pts: 1.0 / (fps * time_base_s),
            fps,
            eof_sent: false,
            last: None,
        };

        let mut wanted: Vec<usize> = indices.to_vec();
        wanted.sort_unstable();
        wanted.dedup();
        let mut got: Vec<(usize, RgbImage)> = Vec::new();
        let mut frame = ffmpeg::frame::Video::empty();
        let mut scaler: Option<(ffmpeg::software::scaling::Context, u32, u32)> = None;
        let mut source_size = (0, 0);
        let ahead = (2.0 * fps) as usize;
        for &target in &wanted {
            let near =
                d.last.is_some_and(|c| c < target && target - c <= ahead) || (d.last.is_none() && target <= ahead);
            if !near {
                d.seek_to(target)?;
            }
            let mut restarted = false;
            loop {
                match d.next_frame(&mut frame)? {
                    None => {
                        return Err(format!(
                            "frame {target} not in the video (it ends after frame {})",
                            d.last.map_or("none".to_string(), |l| l.to_string())
                        ));
                    }
                    Some(idx) if idx < target => continue,
                    Some(idx) if idx == target => break,
                    Some(idx) => {
                        // A seek that landed past the target (a missing key-frame index): decode from
                        // the start once.
                        if restarted {
                            return Err(format!("frame {target} missing from the video (decoded {idx} next)"));
                        }
                        restarted = true;
                        d.seek_to(0)?;
                    }
                }
            }
            let (sw, sh) = (frame.width(), frame.height());
            source_size = (sw, sh);
            let (ow, oh) = output_size(sw, sh, width);
            if scaler.as_ref().is_none_or(|(_, w, h)| (*w, *h) != (sw, sh)) {
                let ctx = ffmpeg::software::scaling::Context::get(
                    frame.format(),
                    sw,
                    sh,
                    ffmpeg::format::Pixel::RGB24,
                    ow,
                    oh,
                    ffmpeg::software::scaling::Flags::AREA | ffmpeg::software::scaling::Flags::ACCURATE_RND,
                )
                .map_err(|e| format!("scaler: {e}"))?;
                scaler = Some((ctx, sw, sh));
            }
            let mut rgb = ffmpeg::frame::Video::empty();
            scaler.as_mut().unwrap().0.run(&frame, &mut rgb).map_err(|e| format!("scaling: {e}"))?;
            let stride = rgb.stride(0);
            let plane = rgb.data(0);
            let row = ow as usize * 3;
            let mut data = Vec::with_capacity(row * oh as usize);
            for y in 0..oh as usize {
                data.extend_from_slice(&plane[y * stride..y * stride + row]);
            }
            got.push((target, RgbImage { width: ow, height: oh, data }));
        }
        let images =
            indices.iter().map(|i| got.iter().find(|(j, _)| j == i).expect("every wanted frame decoded").1.clone());
        Ok((images.collect(), source_size))
    }
}
