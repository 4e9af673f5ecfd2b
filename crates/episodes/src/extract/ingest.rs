//! Each message's values into its streams' buffers: its time (log or header stamp), the
//! selected numbers (checked for length and finiteness) or the camera image, and what happens
//! to a message later than frames already made.

use std::sync::Arc;

use bytes::Bytes;
use quovla_logs::Message;
use quovla_rosmsg::Value;

use super::internal_error;
use super::routes::CameraKind;
use super::run::Run;
use crate::config::{Policy, StreamKind, TimeSource};
use crate::error::{fmt_secs, EpisodeError};
use crate::image::{ImageMsg, RawFields};
use crate::select::extract;
use crate::sync::Sample;
use crate::time::{fmt_ns, header_stamp};

/// A buffered value of a stream.
#[derive(Debug, Clone)]
pub(super) enum Val {
    /// The selected numbers of a state or action part.
    Num(Arc<[f64]>),
    /// A message whose values are unusable, kept so that frames using it are dropped rather
    /// than silently given an older message.
    Bad(&'static str),
    /// A camera message, not yet decoded.
    Img(Arc<ImageMsg>),
}

impl Run<'_> {
    /// The message's time as the stream (`time`) or the reference (`reference_time`) reads it.
    fn stream_time(
        &self,
        msg: &Message,
        value: &Value<'_>,
        time: Option<TimeSource>,
    ) -> Result<u64, EpisodeError> {
        match time {
            Some(TimeSource::Header) => match header_stamp(value) {
                Some(Ok(t)) => Ok(t),
                Some(Err(stamp)) => Err(EpisodeError::BadStamp {
                    path: self.path.clone(),
                    topic: msg.channel.topic.clone(),
                    log_time_ns: msg.log_time_ns,
                    stamp,
                }),
                None => Err(EpisodeError::FieldPath {
                    path: self.path.clone(),
                    topic: format!("{} ({})", msg.channel.topic, msg.channel.message_type),
                    role: "time = \"header\"".into(),
                    message: "field path `header.stamp`: the message has no readable header stamp"
                        .into(),
                }),
            },
            _ => Ok(msg.log_time_ns),
        }
    }

    /// A message later than frames already made: an error, or counted and ignored.
    fn late_message(
        &mut self,
        topic: &str,
        log_t: u64,
        t: u64,
        stream: Option<usize>,
    ) -> Result<(), EpisodeError> {
        let sealed = self
            .segment
            .as_ref()
            .and_then(|s| s.candidates.last().map(|c| c.t))
            .unwrap_or(t);
        match self.policies.time_backwards {
            Policy::Error => Err(EpisodeError::TimeBackwards {
                path: self.path.clone(),
                topic: topic.to_owned(),
                log_time_ns: log_t,
                detail: format!(
                    "its time {} is at or before the frame at {} already made: it arrived more \
                     than sync.reorder_window ({}) after its stamp, or its stamps go backwards; \
                     raise sync.reorder_window or set on_error.time_backwards = \"skip\"",
                    fmt_ns(t),
                    fmt_ns(sealed),
                    fmt_secs(self.plan.reorder_window_ns)
                ),
            }),
            Policy::Skip => {
                if let (Some(i), Some(seg)) = (stream, self.segment.as_mut()) {
                    seg.late[i] += 1;
                }
                Ok(())
            }
        }
    }

    /// Buffers message `msg` as a sample of stream `i`.
    pub(super) fn ingest(
        &mut self,
        i: usize,
        msg: &Message,
        value: &Value<'_>,
        camera: Option<CameraKind>,
    ) -> Result<(), EpisodeError> {
        let plan = self.plan;
        let s = &plan.streams[i];
        let log_t = msg.log_time_ns;
        let t = self.stream_time(msg, value, Some(s.time))?;
        let v = match &s.kind {
            StreamKind::Camera(_) => Val::Img(Arc::new(image_msg(value, camera, &msg.data))),
            StreamKind::Vector(sel) => {
                let mut out = Vec::with_capacity(sel.dim());
                match extract(sel, value, &mut self.joint_caches[i], &mut out) {
                    Err(detail) => match self.policies.length_change {
                        Policy::Error => {
                            return Err(EpisodeError::LengthChange {
                                path: self.path.clone(),
                                topic: s.topic.clone(),
                                log_time_ns: log_t,
                                detail: format!(
                                    "{} ({}): {detail}",
                                    s.role, msg.channel.message_type
                                ),
                            })
                        }
                        Policy::Skip => Val::Bad("length_change"),
                    },
                    Ok(()) => {
                        // The dataset stores float32: a value finite in f64 but not in f32 is
                        // just as unusable.
                        match out.iter().position(|x| !(*x as f32).is_finite()) {
                            Some(d) => match self.policies.non_finite {
                                Policy::Error => {
                                    return Err(EpisodeError::NonFinite {
                                        path: self.path.clone(),
                                        topic: s.topic.clone(),
                                        log_time_ns: log_t,
                                        dimension: s.names.get(d).cloned().unwrap_or_default(),
                                        value: out[d],
                                    })
                                }
                                Policy::Skip => Val::Bad("non_finite"),
                            },
                            None => Val::Num(out.into()),
                        }
                    }
                }
            }
        };
        let seg = self
            .segment
            .as_mut()
            .ok_or_else(|| internal_error(&self.path, "a stream message without an episode"))?;
        if let Val::Bad(kind) = v {
            *seg.bad[i].entry(kind.to_owned()).or_default() += 1;
        }
        if seg.streams[i].push(Sample { t, log_t, v }).is_err() {
            let topic = s.topic.clone();
            self.late_message(&topic, log_t, t, Some(i))?;
        }
        Ok(())
    }

    /// Buffers a reference topic message's time as a frame time to come.
    pub(super) fn ingest_reference(
        &mut self,
        msg: &Message,
        value: &Value<'_>,
    ) -> Result<(), EpisodeError> {
        let log_t = msg.log_time_ns;
        let t = self.stream_time(msg, value, self.plan.reference.as_ref().map(|r| r.1))?;
        let seg = self
            .segment
            .as_mut()
            .ok_or_else(|| internal_error(&self.path, "a reference message without an episode"))?;
        if let Some(r) = seg.reference.as_mut() {
            if r.push(Sample { t, log_t, v: () }).is_err() {
                let topic = msg.channel.topic.clone();
                self.late_message(&topic, log_t, t, None)?;
            }
        }
        Ok(())
    }
}

/// The image fields of a camera message; a structural problem shows up later as a corrupt
/// image (with the file, topic and time).
fn image_msg(value: &Value<'_>, kind: Option<CameraKind>, payload: &Bytes) -> ImageMsg {
    let num = |f: &str| value.field(f).and_then(Value::as_u64).unwrap_or(0);
    let data = value.field("data").and_then(Value::as_bytes).unwrap_or(&[]);
    // A zero-copy slice of the chunk while buffered; `detach` copies it when a frame uses it.
    let inside = {
        let (p, d) = (payload.as_ptr() as usize, data.as_ptr() as usize);
        d >= p && d + data.len() <= p + payload.len()
    };
    let data = if data.is_empty() {
        Bytes::new()
    } else if inside {
        payload.slice_ref(data)
    } else {
        Bytes::copy_from_slice(data)
    };
    match kind {
        Some(CameraKind::Compressed) => ImageMsg {
            raw: None,
            format: value
                .field("format")
                .and_then(Value::as_str)
                .unwrap_or("")
                .to_owned(),
            data,
        },
        _ => ImageMsg {
            raw: Some(RawFields {
                width: u32::try_from(num("width")).unwrap_or(u32::MAX),
                height: u32::try_from(num("height")).unwrap_or(u32::MAX),
                encoding: value
                    .field("encoding")
                    .and_then(Value::as_str)
                    .unwrap_or("")
                    .to_owned(),
                step: u32::try_from(num("step")).unwrap_or(u32::MAX),
                big_endian: num("is_bigendian") != 0,
            }),
            format: String::new(),
            data,
        },
    }
}
