//! Orthographic views of fragments as PNG: front (along the sensor's z), top (along y) and side
//! (along x) panels, each point coloured by its depth along the view axis.
//!
//! `cargo run -p se3et-data --release --example views -- OUT_DIR [SEED] [SCENE] [FRAGMENTS...]`
//!
//! Writes `real_<k>.png` for every real redkitchen fragment in `../shared` (when present) and
//! `synth_<scene>_<k>.png` for the listed fragments of one synthetic indoor scene (default 0 3 6).

// A reporting binary prints what it wrote.
#![allow(clippy::print_stdout)]

use std::io::Write as _;
use std::path::Path;

use se3et_data::synth::indoor;

const PANEL: usize = 360;

fn crc32(bytes: &[u8]) -> u32 {
    let mut crc = 0xffff_ffffu32;
    for &b in bytes {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 == 1 {
                (crc >> 1) ^ 0xedb8_8320
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

fn chunk(out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
    out.extend_from_slice(&(data.len() as u32).to_be_bytes());
    let start = out.len();
    out.extend_from_slice(kind);
    out.extend_from_slice(data);
    let crc = crc32(&out[start..]);
    out.extend_from_slice(&crc.to_be_bytes());
}

/// An 8-bit RGB PNG of `rgb` (row-major, `width * height * 3` bytes).
fn png(width: usize, height: usize, rgb: &[u8]) -> Vec<u8> {
    let mut raw = Vec::with_capacity(height * (width * 3 + 1));
    for row in rgb.chunks(width * 3) {
        raw.push(0);
        raw.extend_from_slice(row);
    }
    let mut z = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::default());
    z.write_all(&raw).expect("in-memory write");
    let idat = z.finish().expect("in-memory write");
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut ihdr = Vec::new();
    ihdr.extend_from_slice(&(width as u32).to_be_bytes());
    ihdr.extend_from_slice(&(height as u32).to_be_bytes());
    ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
    chunk(&mut out, b"IHDR", &ihdr);
    chunk(&mut out, b"IDAT", &idat);
    chunk(&mut out, b"IEND", &[]);
    out
}

/// Near = yellow, far = dark blue.
fn ramp(t: f64) -> [u8; 3] {
    let t = t.clamp(0.0, 1.0);
    [
        (250.0 * (1.0 - t) + 30.0 * t) as u8,
        (220.0 * (1.0 - t) + 40.0 * t) as u8,
        (40.0 * (1.0 - t) + 130.0 * t) as u8,
    ]
}

/// Three panels side by side: (horizontal, vertical, depth) axis triples of the sensor frame.
fn render(points: &[[f32; 3]]) -> Vec<u8> {
    let views = [(0usize, 1usize, 2usize), (0, 2, 1), (2, 1, 0)];
    let width = PANEL * views.len();
    let mut rgb = vec![24u8; width * PANEL * 3];
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for p in points {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    // One scale for all panels, so sizes compare across views and fragments of similar extent.
    let span = (0..3)
        .map(|k| hi[k] - lo[k])
        .fold(0.0f32, f32::max)
        .max(1e-3);
    let scale = (PANEL - 8) as f32 / span;
    for (v, &(a, b, d)) in views.iter().enumerate() {
        // Far points first, so near ones are drawn over them.
        let mut order: Vec<&[f32; 3]> = points.iter().collect();
        order.sort_by(|p, q| q[d].total_cmp(&p[d]));
        for p in order {
            let x = ((p[a] - lo[a]) * scale) as usize + 4;
            let y = ((p[b] - lo[b]) * scale) as usize + 4;
            let colour = ramp(f64::from((p[d] - lo[d]) / (hi[d] - lo[d]).max(1e-3)));
            for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                let (px, py) = ((x + dx).min(PANEL - 1), (y + dy).min(PANEL - 1));
                let at = (py * width + v * PANEL + px) * 3;
                rgb[at..at + 3].copy_from_slice(&colour);
            }
        }
    }
    png(width, PANEL, &rgb)
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let out = Path::new(args.first().map_or("out/views", String::as_str)).to_path_buf();
    let seed: u64 = args.get(1).and_then(|a| a.parse().ok()).unwrap_or(2024);
    let scene: usize = args.get(2).and_then(|a| a.parse().ok()).unwrap_or(0);
    let mut wanted: Vec<usize> = args.iter().skip(3).filter_map(|a| a.parse().ok()).collect();
    if wanted.is_empty() {
        wanted = vec![0, 3, 6];
    }
    std::fs::create_dir_all(&out).expect("output directory");
    let real = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/data/3dmatch_test_samples/fragments/7-scenes-redkitchen");
    for k in [0, 4, 5, 6, 21, 34] {
        if let Ok(points) =
            se3et_data::threedmatch::read_fragment(&real.join(format!("cloud_bin_{k}.npy")))
        {
            let path = out.join(format!("real_{k}.png"));
            std::fs::write(&path, render(&points)).expect("write png");
            println!("{} ({} points)", path.display(), points.len());
        }
    }
    let generated = indoor::generate_scene(&indoor::IndoorConfig::default(), seed, scene)
        .expect("synthetic scene");
    for k in wanted {
        let Some(points) = generated.fragments.get(k) else {
            continue;
        };
        let path = out.join(format!("synth_{scene}_{k}.png"));
        std::fs::write(&path, render(points)).expect("write png");
        println!("{} ({} points)", path.display(), points.len());
    }
}
