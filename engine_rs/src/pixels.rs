//! Pixel-format helpers shared by the compositor backends.

/// Premultiply RGBA8 pixels in place: `c' = round(c * a / 255)`.
///
/// Returns an error if the buffer length is not a multiple of 4.
pub fn premultiply_rgba8(buf: &mut [u8]) -> Result<(), String> {
    if !buf.len().is_multiple_of(4) {
        return Err(format!(
            "RGBA buffer length {} is not a multiple of 4",
            buf.len()
        ));
    }
    for px in buf.chunks_exact_mut(4) {
        let a = px[3] as u32;
        for c in &mut px[..3] {
            // exact rounding of c*a/255 for 8-bit values
            let t = *c as u32 * a + 128;
            *c = ((t + (t >> 8)) >> 8) as u8;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn premultiply_matches_definition() {
        let mut buf = Vec::new();
        for a in 0..=255u32 {
            for c in (0..=255u32).step_by(5) {
                buf.extend_from_slice(&[c as u8, c as u8, c as u8, a as u8]);
            }
        }
        let orig = buf.clone();
        premultiply_rgba8(&mut buf).unwrap();
        for (p, o) in buf.chunks_exact(4).zip(orig.chunks_exact(4)) {
            let want = ((o[0] as f64) * (o[3] as f64) / 255.0).round() as u8;
            assert_eq!(p[0], want, "c={} a={}", o[0], o[3]);
            assert_eq!(p[3], o[3]);
        }
    }

    #[test]
    fn rejects_bad_length() {
        let mut buf = vec![0u8; 7];
        assert!(premultiply_rgba8(&mut buf).is_err());
    }
}
