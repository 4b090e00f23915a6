//! A PNG header claiming any size, with no pixel data: what the decoder's
//! size limit must refuse before it allocates. Shared by the integration
//! tests (tests/common) and the decoder's own unit tests (src/engine/decode.rs).

/// A PNG whose header claims `side x side` pixels, with no pixel data.
pub fn png_claiming(side: u32) -> Vec<u8> {
    let mut bytes = vec![0x89, b'P', b'N', b'G', 0x0d, 0x0a, 0x1a, 0x0a];
    let mut ihdr = b"IHDR".to_vec();
    ihdr.extend(side.to_be_bytes());
    ihdr.extend(side.to_be_bytes());
    ihdr.extend([8, 2, 0, 0, 0]);
    bytes.extend(13u32.to_be_bytes());
    bytes.extend(&ihdr);
    bytes.extend(crc32(&ihdr).to_be_bytes());
    // An empty IDAT and IEND, so the header parses as a whole PNG's would.
    for chunk in [&b"IDAT"[..], &b"IEND"[..]] {
        bytes.extend(0u32.to_be_bytes());
        bytes.extend(chunk);
        bytes.extend(crc32(chunk).to_be_bytes());
    }
    bytes
}

fn crc32(data: &[u8]) -> u32 {
    let mut crc = 0xffff_ffffu32;
    for &b in data {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 != 0 { (crc >> 1) ^ 0xedb8_8320 } else { crc >> 1 };
        }
    }
    !crc
}
