//! Fuzzes the checkpoint reader: container sniffing, zip, pickle, tensor records, conversion.
//!
//! The first byte picks the mode: even → the rest is a whole input file (torch zip,
//! safetensors or anything else); odd → the rest is `data.pkl` inside an otherwise valid torch
//! zip with a few small storages, so the fuzzer spends its time in the pickle reader and the
//! tensor-record checks instead of in zip framing.
#![no_main]

use std::io::{Cursor, Write};
use std::path::Path;

use cvrecon_model::model::StorageDtype;
use cvrecon_tools::{convert, Checkpoint};
use libfuzzer_sys::fuzz_target;

fn torch_zip(pkl: &[u8]) -> Option<Vec<u8>> {
    let mut zip = zip::ZipWriter::new(Cursor::new(Vec::new()));
    let options =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    zip.start_file("archive/data.pkl", options).ok()?;
    zip.write_all(pkl).ok()?;
    for (key, len) in [("0", 64usize), ("1", 256), ("2", 4), ("3", 0)] {
        zip.start_file(format!("archive/data/{key}"), options)
            .ok()?;
        let bytes: Vec<u8> = (0..len).map(|i| (i * 37 % 251) as u8).collect();
        zip.write_all(&bytes).ok()?;
    }
    zip.start_file("archive/byteorder", options).ok()?;
    zip.write_all(b"little").ok()?;
    Some(zip.finish().ok()?.into_inner())
}

fuzz_target!(|data: &[u8]| {
    let Some((&mode, rest)) = data.split_first() else {
        return;
    };
    let file = if mode % 2 == 0 {
        rest.to_vec()
    } else {
        match torch_zip(rest) {
            Some(file) => file,
            None => return,
        }
    };
    let path = Path::new("fuzz.ckpt");
    if let Ok(ckpt) = Checkpoint::from_bytes(path, &file) {
        // Exercise config inference and validation on whatever came out.
        let _ = convert(&ckpt, StorageDtype::F16);
    }
    // The model-file reader must be just as robust.
    let _ = cvrecon_model::model::HostModel::from_bytes(rest);
});
