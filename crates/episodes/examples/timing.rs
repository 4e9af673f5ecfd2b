//! Times an extraction against the bare codec floor on the same log (`make bench`'s large
//! logs): `cargo run --release -p quovla-episodes --example timing -- CONFIG LOG [read|floor]`.
//! `read` also times reading and decoding the messages alone; `floor` the codec floor.
//!
//! The floor is [`quovla_episodes::image::codec_floor`] over the camera messages a 10 fps
//! grid would pick (every `rate / fps`-th), read into memory first, so it is decode + resize +
//! encode alone, with the same rayon scheduling.

use std::collections::HashSet;
use std::time::Instant;

use quovla_episodes::image::{codec_floor, ImageInput};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let config = quovla_episodes::ConvertConfig::load(args.next().ok_or("CONFIG")?.as_ref())?;
    let path = args.next().ok_or("LOG")?;
    let (t, cpu) = (Instant::now(), cpu_seconds());
    let episodes = quovla_episodes::extract_episodes(path.as_ref(), &config, &Default::default())?;
    let extract_s = t.elapsed().as_secs_f64();
    let extract_cpu = cpu_seconds() - cpu;
    let frames: usize = episodes.iter().map(|(e, _)| e.len()).sum();
    println!(
        "extract: {} episodes, {frames} frames, {extract_s:.2} s, cpu {extract_cpu:.2} s",
        episodes.len()
    );
    drop(episodes);

    let what = args.next().unwrap_or_default();
    let log = quovla_logs::open(path.as_ref())?;
    if what == "read" {
        let t = Instant::now();
        let topics: HashSet<String> = config
            .cameras()
            .iter()
            .map(|c| c.topic.clone())
            .chain(["/joint_states".to_string(), "/arm/command".to_string()])
            .collect();
        let mut decoder = quovla_logs::Decoder::new();
        let mut n = 0usize;
        for m in log.messages_on(Some(&topics))? {
            let m = m?;
            n += decoder.decode(&m).map(|_| 1)?;
        }
        println!(
            "read + decode {n} messages: {:.2} s",
            t.elapsed().as_secs_f64()
        );
        return Ok(());
    }
    if what != "floor" {
        return Ok(());
    }
    // The floor: the same number of images per camera, decoded from the log beforehand.
    let mut floor_s = 0.0;
    for cam in config.cameras() {
        let topics = HashSet::from([cam.topic.clone()]);
        let mut decoder = quovla_logs::Decoder::new();
        let msgs: Vec<_> = log.messages_on(Some(&topics))?.collect::<Result<_, _>>()?;
        let step = (msgs.len() as f64 / frames.max(1) as f64).max(1.0);
        let picked: Vec<_> = (0..frames)
            .map(|k| &msgs[((k as f64 * step) as usize).min(msgs.len() - 1)])
            .collect();
        let values: Vec<_> = picked
            .iter()
            .map(|m| decoder.decode(m))
            .collect::<Result<_, _>>()?;
        let inputs: Vec<ImageInput<'_>> = values
            .iter()
            .map(|v| {
                let num = |f: &str| v.field(f).and_then(|x| x.as_u64()).unwrap_or(0) as u32;
                let data = v.field("data").and_then(|x| x.as_bytes()).unwrap_or(&[]);
                match v.field("encoding").and_then(|x| x.as_str()) {
                    Some(encoding) => ImageInput::Raw {
                        width: num("width"),
                        height: num("height"),
                        encoding,
                        step: num("step"),
                        big_endian: false,
                        data,
                    },
                    None => ImageInput::Compressed {
                        format: v.field("format").and_then(|x| x.as_str()).unwrap_or(""),
                        data,
                    },
                }
            })
            .collect();
        let (t, cpu) = (Instant::now(), cpu_seconds());
        let out = codec_floor(&inputs, cam.resize, cam.output);
        let s = t.elapsed().as_secs_f64();
        let c = cpu_seconds() - cpu;
        floor_s += s;
        let ok = out.iter().filter(|r| r.is_ok()).count();
        println!(
            "floor {}: {ok}/{} images, {s:.2} s, cpu {c:.2} s",
            cam.name,
            inputs.len()
        );
    }
    println!(
        "extract / floor = {:.2} ({extract_s:.2} s / {floor_s:.2} s)",
        extract_s / floor_s.max(1e-9)
    );
    Ok(())
}

/// CPU time (user + system, all threads) of this process so far, from `/proc/self/stat`, in
/// seconds (10 ms ticks); 0 where that file is unreadable. On a shared machine it is steadier
/// than wall time, which also counts the time other processes held the cores.
fn cpu_seconds() -> f64 {
    const TICKS_PER_SECOND: f64 = 100.0; // USER_HZ, fixed by the Linux ABI
    let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else {
        return 0.0;
    };
    // Fields after the parenthesised command name: state is the first, utime the 12th.
    let Some((_, rest)) = stat.rsplit_once(')') else {
        return 0.0;
    };
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let tick = |i: usize| {
        fields
            .get(i)
            .and_then(|v| v.parse::<f64>().ok())
            .unwrap_or(0.0)
    };
    (tick(11) + tick(12)) / TICKS_PER_SECOND
}
