//! Decoding an RLDS step's encoded image to RGB, to the same bytes TFDS returns.
//!
//! TFDS decodes with TensorFlow's `decode_image`, whose JPEG path is libjpeg-turbo with the
//! fast integer IDCT (TensorFlow's chosen default) and fancy upsampling; an accurate-IDCT
//! decoder differs from it by several levels per pixel. So JPEG goes through libjpeg-turbo
//! itself with `TJFLAG_FASTDCT`, opened at run time (`libturbojpeg.so.0`, Debian's
//! `libturbojpeg0`) so binaries that never read a JPEG episode do not need it. PNG is
//! lossless: any decoder gives the same bytes.

use std::sync::OnceLock;

/// An RGB frame, `height × width × 3`.
#[derive(Debug, Clone, PartialEq)]
pub struct Rgb {
    /// Row-major interleaved bytes.
    pub bytes: Vec<u8>,
    /// Rows.
    pub height: usize,
    /// Columns.
    pub width: usize,
}

/// Decodes a JPEG or PNG (told apart by their signatures) to RGB.
pub fn decode_rgb(encoded: &[u8]) -> Result<Rgb, String> {
    if encoded.starts_with(&[0x89, b'P', b'N', b'G']) {
        decode_png(encoded)
    } else if encoded.starts_with(&[0xff, 0xd8]) {
        decode_jpeg(encoded)
    } else {
        Err(format!("neither a JPEG nor a PNG image (starts {:02x?})", &encoded[..encoded.len().min(4)]))
    }
}

fn decode_png(encoded: &[u8]) -> Result<Rgb, String> {
    let mut decoder = png::Decoder::new(encoded);
    // Palettes expanded, as TensorFlow's decode_png does.
    decoder.set_transformations(png::Transformations::EXPAND);
    let mut reader = decoder.read_info().map_err(|e| format!("PNG: {e}"))?;
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).map_err(|e| format!("PNG: {e}"))?;
    if info.bit_depth != png::BitDepth::Eight {
        return Err(format!("PNG: {:?}-bit samples; RLDS images are 8-bit", info.bit_depth));
    }
    let (height, width) = (info.height as usize, info.width as usize);
    let px = &buf[..info.buffer_size()];
    let bytes = match info.color_type {
        png::ColorType::Rgb => px.to_vec(),
        png::ColorType::Rgba => px.chunks_exact(4).flat_map(|p| [p[0], p[1], p[2]]).collect(),
        png::ColorType::Grayscale => px.iter().flat_map(|&g| [g, g, g]).collect(),
        png::ColorType::GrayscaleAlpha => px.chunks_exact(2).flat_map(|p| [p[0], p[0], p[0]]).collect(),
        other => return Err(format!("PNG: unexpected colour type {other:?} after expansion")),
    };
    Ok(Rgb { bytes, height, width })
}

type Handle = *mut std::ffi::c_void;

/// The few libjpeg-turbo entry points the decode needs.
struct TurboJpeg {
    init: unsafe extern "C" fn() -> Handle,
    header: unsafe extern "C" fn(Handle, *const u8, std::ffi::c_ulong, *mut i32, *mut i32, *mut i32, *mut i32) -> i32,
    decompress: unsafe extern "C" fn(Handle, *const u8, std::ffi::c_ulong, *mut u8, i32, i32, i32, i32, i32) -> i32,
    error: unsafe extern "C" fn(Handle) -> *const std::ffi::c_char,
    error_code: unsafe extern "C" fn(Handle) -> i32,
    destroy: unsafe extern "C" fn(Handle) -> i32,
    _library: libloading::Library,
}

/// `TJPF_RGB`, `TJFLAG_FASTDCT` and `TJERR_WARNING` of `turbojpeg.h`.
const TJPF_RGB: i32 = 0;
const TJFLAG_FASTDCT: i32 = 2048;
const TJERR_WARNING: i32 = 0;

/// Frames larger than this are refused before their buffer is allocated: a damaged header
/// could otherwise ask for gigabytes.
const MAX_PIXELS: usize = 1 << 26;

fn turbojpeg() -> Result<&'static TurboJpeg, String> {
    static LIBRARY: OnceLock<Result<TurboJpeg, String>> = OnceLock::new();
    LIBRARY
        .get_or_init(|| {
            let missing = |e: libloading::Error| format!("JPEG images need libjpeg-turbo's libturbojpeg.so.0 (Debian: apt install libturbojpeg0): {e}");
            // SAFETY: loading the system's libjpeg-turbo runs no initialisers beyond libc's,
            // and each symbol's type is its declaration in turbojpeg.h (API version 2.x).
            unsafe {
                let library = libloading::Library::new("libturbojpeg.so.0").map_err(missing)?;
                Ok(TurboJpeg {
                    init: *library.get(b"tjInitDecompress\0").map_err(missing)?,
                    header: *library.get(b"tjDecompressHeader3\0").map_err(missing)?,
                    decompress: *library.get(b"tjDecompress2\0").map_err(missing)?,
                    error: *library.get(b"tjGetErrorStr2\0").map_err(missing)?,
                    error_code: *library.get(b"tjGetErrorCode\0").map_err(missing)?,
                    destroy: *library.get(b"tjDestroy\0").map_err(missing)?,
                    _library: library,
                })
            }
        })
        .as_ref()
        .map_err(Clone::clone)
}

fn decode_jpeg(encoded: &[u8]) -> Result<Rgb, String> {
    let tj = turbojpeg()?;
    let len = encoded.len() as std::ffi::c_ulong;
    // SAFETY: the handle is created, used and destroyed here only; `encoded` outlives every
    // call that reads it, and the output buffer holds exactly width × height × 3 bytes, the
    // size tjDecompress2 writes for TJPF_RGB with pitch 0 at the header's own dimensions.
    unsafe {
        let handle = (tj.init)();
        if handle.is_null() {
            return Err("JPEG: libturbojpeg could not create a decompressor".into());
        }
        let fail = |what: &str| {
            let message = std::ffi::CStr::from_ptr((tj.error)(handle)).to_string_lossy().into_owned();
            (tj.destroy)(handle);
            Err(format!("JPEG: {what}: {message}"))
        };
        let (mut width, mut height, mut subsampling, mut colorspace) = (0, 0, 0, 0);
        if (tj.header)(handle, encoded.as_ptr(), len, &mut width, &mut height, &mut subsampling, &mut colorspace) != 0 {
            return fail("header");
        }
        let (w, h) = (width.max(0) as usize, height.max(0) as usize);
        if w * h == 0 || w * h > MAX_PIXELS {
            (tj.destroy)(handle);
            return Err(format!("JPEG: header says {w}×{h} pixels"));
        }
        let mut bytes = vec![0u8; w * h * 3];
        // A warning (extraneous bytes, say) still decodes the whole image, as TensorFlow reads it.
        if (tj.decompress)(handle, encoded.as_ptr(), len, bytes.as_mut_ptr(), width, 0, height, TJPF_RGB, TJFLAG_FASTDCT) != 0
            && (tj.error_code)(handle) != TJERR_WARNING
        {
            return fail("decode");
        }
        (tj.destroy)(handle);
        Ok(Rgb { bytes, height: h, width: w })
    }
}
