// Reading values out of the fuzzer's bytes (shared by the targets through `include!`).
struct Bytes<'a>(&'a [u8]);

impl Bytes<'_> {
    fn u8(&mut self) -> u8 {
        let (v, rest) = self.0.split_first().map_or((0, &[][..]), |(v, r)| (*v, r));
        self.0 = rest;
        v
    }
    fn f32(&mut self) -> f32 {
        f32::from_le_bytes([self.u8(), self.u8(), self.u8(), self.u8()])
    }
    /// Mostly ordinary values, sometimes any bit pattern (NaN, inf, denormals, huge).
    fn value(&mut self) -> f32 {
        match self.u8() % 8 {
            0 => self.f32(),
            1 => [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, f32::MIN_POSITIVE / 8.0, 1e30, -1e30, 0.0, -0.0]
                [self.u8() as usize % 8],
            k => (self.u8() as f32 - 128.0) / [1.0, 16.0, 255.0, 64.0, 4.0, 2.0, 8.0][k as usize - 1],
        }
    }
}
