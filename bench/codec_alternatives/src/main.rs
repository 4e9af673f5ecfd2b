//! Per-image cost of the codec steps of `quovla convert` (image 0.25: zune-jpeg decode,
//! `imageops::resize` Triangle 640×480 → 224×168, `JpegEncoder` q90 at 224×224) against
//! alternatives, single thread, on a folder of 640×480 JPEGs (see Cargo.toml for how to run).

use image::codecs::jpeg::JpegEncoder;
use image::{imageops::FilterType, ExtendedColorType, ImageEncoder, ImageReader, RgbImage};
use std::io::Cursor;
use std::time::Instant;
fn main() {
    let mut files: Vec<_> =
        std::fs::read_dir(std::env::args().nth(1).expect("a folder of JPEG files"))
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
    files.sort();
    let data: Vec<Vec<u8>> = files.iter().map(|p| std::fs::read(p).unwrap()).collect();
    let n = data.len() as f64;
    let ms = |t: Instant| t.elapsed().as_secs_f64() * 1e3 / n;
    let t = Instant::now();
    let dec: Vec<RgbImage> = data
        .iter()
        .map(|d| {
            ImageReader::with_format(Cursor::new(d), image::ImageFormat::Jpeg)
                .decode()
                .unwrap()
                .into_rgb8()
        })
        .collect();
    println!("image(zune) decode 640x480: {:.2} ms", ms(t));
    let t = Instant::now();
    for d in &data {
        let mut dd = jpeg_decoder::Decoder::new(Cursor::new(d));
        dd.decode().unwrap();
    }
    println!("jpeg-decoder decode full:   {:.2} ms", ms(t));
    let t = Instant::now();
    for d in &data {
        let mut dd = jpeg_decoder::Decoder::new(Cursor::new(d));
        dd.scale(320, 240).unwrap();
        dd.decode().unwrap();
    }
    println!("jpeg-decoder decode 1/2:    {:.2} ms", ms(t));
    let t = Instant::now();
    let rs: Vec<RgbImage> = dec
        .iter()
        .map(|i| image::imageops::resize(i, 224, 168, FilterType::Triangle))
        .collect();
    println!("image resize Triangle:      {:.2} ms", ms(t));
    use fast_image_resize as fr;
    let mut rz = fr::Resizer::new();
    let opts =
        fr::ResizeOptions::new().resize_alg(fr::ResizeAlg::Convolution(fr::FilterType::Bilinear));
    let t = Instant::now();
    let mut fast = Vec::new();
    for i in &dec {
        let src = fr::images::ImageRef::new(i.width(), i.height(), i.as_raw(), fr::PixelType::U8x3)
            .unwrap();
        let mut dst = fr::images::Image::new(224, 168, fr::PixelType::U8x3);
        rz.resize(&src, &mut dst, &opts).unwrap();
        fast.push(RgbImage::from_raw(224, 168, dst.into_vec()).unwrap());
    }
    println!(
        "fast_image_resize Bilinear: {:.2} ms  (cpu ext {:?})",
        ms(t),
        rz.cpu_extensions()
    );
    let diff: f64 = rs
        .iter()
        .zip(&fast)
        .map(|(a, b)| {
            a.as_raw()
                .iter()
                .zip(b.as_raw())
                .map(|(x, y)| (*x as f64 - *y as f64).abs())
                .sum::<f64>()
                / a.as_raw().len() as f64
        })
        .sum::<f64>()
        / n;
    println!("  mean |image - fir| = {diff:.3} grey levels");
    let padded: Vec<RgbImage> = rs
        .iter()
        .map(|r| {
            let mut o = RgbImage::new(224, 224);
            image::imageops::replace(&mut o, r, 0, 28);
            o
        })
        .collect();
    let t = Instant::now();
    let mut sz = 0;
    for p in &padded {
        let mut buf = Vec::new();
        JpegEncoder::new_with_quality(&mut buf, 90)
            .write_image(p.as_raw(), 224, 224, ExtendedColorType::Rgb8)
            .unwrap();
        sz += buf.len();
    }
    println!(
        "image JpegEncoder q90:      {:.2} ms ({} B)",
        ms(t),
        sz / data.len()
    );
    let t = Instant::now();
    let mut sz = 0;
    for p in &padded {
        let mut buf = Vec::new();
        jpeg_encoder::Encoder::new(&mut buf, 90)
            .encode(p.as_raw(), 224, 224, jpeg_encoder::ColorType::Rgb)
            .unwrap();
        sz += buf.len();
    }
    println!(
        "jpeg-encoder q90:           {:.2} ms ({} B)",
        ms(t),
        sz / data.len()
    );
}
