//! The convert config (TOML; `schemas/convert.schema.json` describes it, `docs/convert.md`
//! explains it): what the user writes ([`ConfigSpec`], in [`spec`]), how it is loaded
//! ([`ConvertConfig`], in [`load`]) and checked and compiled ([`compile`], [`parts`]) into the
//! form the extractor runs ([`Plan`], in [`plan`]), and the output features it declares
//! ([`features`]).

mod compile;
mod features;
mod load;
mod parts;
mod plan;
mod spec;

pub use features::{FeatureSpec, Features};
pub use load::ConvertConfig;
pub use plan::CameraPlan;
pub(crate) use plan::{ActionPlan, Plan, StreamKind};
pub use spec::{
    ActionSpec, CameraFormat, CameraSpec, ChunkSpec, ConfigSpec, Derive, EpisodesSpec, ImageFormat,
    ImagesSpec, MarkerWhen, OnErrorSpec, PartSpec, PngCompression, Policy, SizeSpec, StateSpec,
    SyncSpec, TaskFileSpec, TaskSpec, TimeSource, VideoCodecSpec, VideoOptions,
};
