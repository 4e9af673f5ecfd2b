//! One state or action part compiled: its topic, its selection (field paths or joint names),
//! its dimension names, time and `max_age`; and the check that a vector's names are unique.

use super::compile::{check_secs, check_topic, invalid, Invalid};
use super::plan::{StreamKind, StreamPlan};
use super::spec::{ConfigSpec, PartSpec};
use crate::select::{FieldSel, PartSel};

/// The stream of part `p` (config key `key`) and its dimension names.
pub(super) fn compile_part(
    p: &PartSpec,
    key: &str,
    spec: &ConfigSpec,
    default_age: u64,
) -> Result<(StreamPlan, Vec<String>), Invalid> {
    let k = |s: &str| format!("{key}.{s}");
    check_topic(&k("topic"), &p.topic)?;
    let sel = match (&p.fields, &p.joints) {
        (Some(_), Some(_)) => {
            return Err(invalid(
                k("joints"),
                "give either `fields` or `joints`, not both (use two parts for both)",
            ))
        }
        (None, None) => return Err(invalid(
            key,
            "a part needs `fields = [...]` (field paths) or `joints = [...]` (JointState names)",
        )),
        (Some(fields), None) => {
            if p.field.is_some() {
                return Err(invalid(
                    k("field"),
                    "`field` goes with `joints`; with `fields`, write full paths",
                ));
            }
            if fields.is_empty() {
                return Err(invalid(k("fields"), "an empty list"));
            }
            let mut sels = Vec::new();
            for (i, f) in fields.iter().enumerate() {
                sels.push(
                    FieldSel::parse(f).map_err(|m| invalid(format!("{key}.fields[{i}]"), m))?,
                );
            }
            PartSel::Fields(sels)
        }
        (None, Some(joints)) => {
            if joints.is_empty() {
                return Err(invalid(k("joints"), "an empty list"));
            }
            for (i, j) in joints.iter().enumerate() {
                if j.is_empty() {
                    return Err(invalid(format!("{key}.joints[{i}]"), "an empty joint name"));
                }
                if joints[..i].contains(j) {
                    return Err(invalid(
                        format!("{key}.joints[{i}]"),
                        format!("joint `{j}` is listed twice"),
                    ));
                }
            }
            let field = p.field.clone().unwrap_or_else(|| "position".into());
            crate::select::check_path_syntax(&field).map_err(|m| invalid(k("field"), m))?;
            PartSel::Joints {
                joints: joints.clone(),
                field,
            }
        }
    };
    let names = match &p.names {
        Some(n) => {
            if n.len() != sel.dim() {
                return Err(invalid(
                    k("names"),
                    format!(
                        "{} names for {} dimensions (the fields/joints select {})",
                        n.len(),
                        sel.dim(),
                        sel.dim()
                    ),
                ));
            }
            if let Some(i) = n.iter().position(|s| s.is_empty()) {
                return Err(invalid(format!("{key}.names[{i}]"), "an empty name"));
            }
            n.clone()
        }
        None => sel.default_names(),
    };
    let max_age_ns = match p.max_age {
        Some(a) => check_secs(&k("max_age"), a, false)?,
        None => default_age,
    };
    Ok((
        StreamPlan {
            role: key.to_owned(),
            topic: p.topic.clone(),
            time: p.time.unwrap_or(spec.sync.time),
            max_age_ns,
            interpolate: p.interpolate,
            kind: StreamKind::Vector(sel),
            names: names.clone(),
        },
        names,
    ))
}

/// Names become info.json `names` and column meanings: they must be unique in a vector.
pub(super) fn check_unique_names(
    what: &str,
    names: &[String],
    parts: &[PartSpec],
    parts_key: &str,
) -> Result<(), Invalid> {
    let mut seen = std::collections::HashMap::new();
    // Which part each dimension comes from, for the key of the error.
    let mut owner = Vec::new();
    for (i, p) in parts.iter().enumerate() {
        let dim = match (&p.fields, &p.joints) {
            (Some(f), _) => f
                .iter()
                .map(|s| FieldSel::parse(s).map(|f| f.dim()).unwrap_or(1))
                .sum(),
            (_, Some(j)) => j.len(),
            _ => 0,
        };
        owner.extend(std::iter::repeat_n(i, dim));
    }
    for (d, n) in names.iter().enumerate() {
        if let Some(prev) = seen.insert(n.as_str(), d) {
            let part = owner.get(d).copied().unwrap_or(0);
            return Err(invalid(
                format!("{parts_key}[{part}]"),
                format!(
                    "{what} dimensions {prev} and {d} are both named `{n}`; give the parts \
                     distinct `names`"
                ),
            ));
        }
    }
    Ok(())
}
