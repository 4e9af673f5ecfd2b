//! Camera messages as the extractor holds them; decoding, resizing and encoding are
//! [`quovla_image`]'s (re-exported here).

use bytes::Bytes;

pub use quovla_image::{
    codec_floor, decode_rgb, encode, process_image, resize_with_pad, resized_size, EncodedImage,
    ImageError, ImageFormat, ImageInput, OutputFormat, PngCompression, MAX_SIDE,
};

/// An owned copy of a camera message's image, held until the frames that use it are made.
/// The data is copied out of the log's chunk so that holding it does not keep the whole
/// decompressed chunk alive.
#[derive(Debug, Clone)]
pub(crate) struct ImageMsg {
    /// Raw image fields, or `None` for a compressed image.
    pub raw: Option<RawFields>,
    /// Compressed: the `format` field.
    pub format: String,
    /// The pixel or compressed bytes.
    pub data: Bytes,
}

/// The size fields of a `sensor_msgs/Image`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RawFields {
    /// Pixels per row.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// The encoding.
    pub encoding: String,
    /// Bytes per row.
    pub step: u32,
    /// Big-endian 16-bit samples.
    pub big_endian: bool,
}

impl ImageMsg {
    /// A copy that owns only its own bytes.
    pub(crate) fn detach(&self) -> ImageMsg {
        ImageMsg {
            raw: self.raw.clone(),
            format: self.format.clone(),
            data: Bytes::copy_from_slice(&self.data),
        }
    }

    /// The message as a codec input.
    pub fn input(&self) -> ImageInput<'_> {
        match &self.raw {
            Some(r) => ImageInput::Raw {
                width: r.width,
                height: r.height,
                encoding: &r.encoding,
                step: r.step,
                big_endian: r.big_endian,
                data: &self.data,
            },
            None => ImageInput::Compressed {
                format: &self.format,
                data: &self.data,
            },
        }
    }
}
