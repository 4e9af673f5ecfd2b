//! What each topic of the log feeds (streams, the reference, the task, markers, gaps), and the
//! checks made before any message is read: every configured topic is in the log, and each
//! channel's type and field paths fit what the config reads on it.

use std::collections::{HashMap, HashSet};

use quovla_logs::Channel;
use quovla_rosmsg::{PathType, Primitive};

use super::run::Run;
use crate::config::{ConfigSpec, Plan, Policy, StreamKind, TimeSource};
use crate::error::EpisodeError;

/// What a topic feeds.
#[derive(Debug, Default, Clone)]
pub(super) struct Routes {
    /// The plan's streams (indexes) sampled from it.
    pub(super) streams: Vec<usize>,
    /// It gives the frame times (`sync.reference`).
    pub(super) reference: bool,
    /// It carries the task prompt (`task.topic`).
    pub(super) task: bool,
    /// Its messages cut episodes (`episodes.marker`).
    pub(super) marker: bool,
    /// Its silence cuts episodes (`episodes.gap_topics`, `episodes.max_gap`).
    pub(super) gap: bool,
}

/// Which kind of camera message a channel carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum CameraKind {
    /// `sensor_msgs/Image`.
    Raw,
    /// `sensor_msgs/CompressedImage`.
    Compressed,
}

/// The routes of every topic the config reads.
pub(super) fn routes(plan: &Plan, spec: &ConfigSpec) -> HashMap<String, Routes> {
    let mut routes: HashMap<String, Routes> = HashMap::new();
    for (i, s) in plan.streams.iter().enumerate() {
        routes.entry(s.topic.clone()).or_default().streams.push(i);
    }
    if let Some((t, _)) = &plan.reference {
        routes.entry(t.clone()).or_default().reference = true;
    }
    // Gap topics default to the sampled streams (not the task or marker topics, which may
    // keep publishing while the robot is idle).
    let gap_topics: Vec<String> = match &spec.episodes.gap_topics {
        Some(t) => t.clone(),
        None if plan.max_gap_ns.is_some() => routes.keys().cloned().collect(),
        None => Vec::new(),
    };
    for t in &gap_topics {
        routes.entry(t.clone()).or_default().gap = true;
    }
    if let Some(t) = &spec.task.topic {
        routes.entry(t.clone()).or_default().task = true;
    }
    if let Some(t) = &spec.episodes.marker {
        routes.entry(t.clone()).or_default().marker = true;
    }
    routes
}

impl Run<'_> {
    /// Every configured topic must be in the log; the task topic only when nothing else can
    /// give the task.
    pub(super) fn check_topics(&mut self) -> Result<(), EpisodeError> {
        let channels = self.log.channels();
        let present: HashSet<&str> = channels.iter().map(|c| c.topic.as_str()).collect();
        let mut missing: Option<(String, String)> = None;
        let mut roles: Vec<(String, String)> = Vec::new();
        for s in &self.plan.streams {
            roles.push((s.topic.clone(), s.role.clone()));
        }
        if let Some((t, _)) = &self.plan.reference {
            roles.push((t.clone(), "sync.reference".into()));
        }
        if let Some(t) = &self.spec.episodes.marker {
            roles.push((t.clone(), "episodes.marker".into()));
        }
        if let Some(ts) = &self.spec.episodes.gap_topics {
            for t in ts {
                roles.push((t.clone(), "episodes.gap_topics".into()));
            }
        }
        if let Some(t) = &self.spec.task.topic {
            if self.fallback_task.is_none() {
                roles.push((t.clone(), "task.topic".into()));
            }
        }
        for (topic, role) in roles {
            if !present.contains(topic.as_str()) {
                missing = Some((topic, role));
                break;
            }
        }
        if let Some((topic, role)) = missing {
            let mut names: Vec<&str> = present.iter().copied().collect();
            names.sort_unstable();
            let err = EpisodeError::MissingTopic {
                path: self.path.clone(),
                topic,
                role,
                present: names.join(", "),
            };
            return match self.policies.missing_topic {
                Policy::Error => Err(err),
                Policy::Skip => {
                    self.skipped_log = Some(err.to_string());
                    Ok(())
                }
            };
        }
        for c in channels {
            if self.routes.contains_key(&c.topic) {
                self.check_channel(&c)?;
            }
        }
        Ok(())
    }

    /// Checks a channel's type and every field path the config reads on it, once.
    pub(super) fn check_channel(
        &mut self,
        channel: &Channel,
    ) -> Result<Option<CameraKind>, EpisodeError> {
        if let Some(kind) = self.checked.get(&channel.id) {
            return Ok(*kind);
        }
        let routes = self.routes.get(&channel.topic).cloned().unwrap_or_default();
        let schema = self
            .decoder
            .schema(channel)
            .map_err(|source| EpisodeError::Log {
                path: self.path.clone(),
                cause: Box::new(source),
            })?;
        let field_err = |role: &str, field_path: &str, message: String| EpisodeError::FieldPath {
            path: self.path.clone(),
            topic: format!("{} ({})", channel.topic, channel.message_type),
            role: role.to_owned(),
            message: format!("field path `{field_path}`: {message}"),
        };
        let header_ok = schema.path_type("header.stamp").is_ok();
        let mut camera = None;
        for &i in &routes.streams {
            let s = &self.plan.streams[i];
            if s.time == TimeSource::Header && !header_ok {
                return Err(field_err(
                    &s.role,
                    "header.stamp",
                    "the message has no header stamp; use time = \"log\" for this stream".into(),
                ));
            }
            match &s.kind {
                StreamKind::Camera(_) => {
                    let normalized = quovla_rosmsg::normalize_type_name(&channel.message_type)
                        .unwrap_or_default();
                    camera = Some(match normalized.as_str() {
                        "sensor_msgs/Image" => CameraKind::Raw,
                        "sensor_msgs/CompressedImage" => CameraKind::Compressed,
                        _ => {
                            return Err(EpisodeError::WrongType {
                                path: self.path.clone(),
                                topic: channel.topic.clone(),
                                role: s.role.clone(),
                                found: channel.message_type.clone(),
                                expected: "sensor_msgs/Image or sensor_msgs/CompressedImage".into(),
                            })
                        }
                    });
                }
                StreamKind::Vector(sel) => {
                    sel.check(&schema)
                        .map_err(|(p, m)| field_err(&s.role, &p, m))?;
                }
            }
        }
        if routes.reference {
            if let Some((_, TimeSource::Header)) = &self.plan.reference {
                if !header_ok {
                    return Err(field_err(
                        "sync.reference",
                        "header.stamp",
                        "the message has no header stamp; use reference_time = \"log\"".into(),
                    ));
                }
            }
        }
        if routes.task {
            let f = &self.spec.task.field;
            match schema.path_type(f) {
                Ok(PathType::Primitive(Primitive::String | Primitive::WString)) => {}
                Ok(_) => return Err(field_err("task.topic", f, "is not a string".into())),
                Err(e) => return Err(field_err("task.topic", f, e.to_string())),
            }
        }
        if routes.marker {
            if let Some(f) = &self.spec.episodes.marker_field {
                schema
                    .path_type(f)
                    .map_err(|e| field_err("episodes.marker_field", f, e.to_string()))?;
            }
        }
        self.checked.insert(channel.id, camera);
        Ok(camera)
    }
}
