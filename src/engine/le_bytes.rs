//! Little-endian f32 / f64 values of a tensor's bytes, shared by the file readers and the wire
//! codec (whole values only: safetensors has checked the length against the shape).

pub(crate) fn le_f32(data: &[u8]) -> impl Iterator<Item = f32> + '_ {
    data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
}

pub(crate) fn le_f64(data: &[u8]) -> impl Iterator<Item = f64> + '_ {
    data.chunks_exact(8).map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
}
