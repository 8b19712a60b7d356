/// A seeded byte mutator for the short fuzz runs that `cargo test` does on stable Rust (the long
/// libFuzzer runs are in `fuzz/`): each mutant stacks 1 to 4 edits (bit flip, a byte set to a
/// value that matters to msgpack / JSON / safetensors headers, an insertion, a deletion, a
/// truncation, a duplicated slice), so every run of the tests tries the same inputs.
struct Mutator(u64);

impl Mutator {
    fn new(seed: u64) -> Self {
        Self(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1)
    }

    /// xorshift64*.
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }

    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }

    fn mutate(&mut self, input: &[u8]) -> Vec<u8> {
        const INTERESTING: &[u8] = &[
            0x00, 0x01, 0x7f, 0x80, 0xff, 0xc0, 0xc1, 0xc4, 0xc6, 0xcb, 0xdc, 0xdd, 0xde, 0xdf,
            b'[', b']', b'{', b'}', b'"', b',', b':', b'-', b'9', b'e', b'.',
        ];
        let mut out = input.to_vec();
        for _ in 0..1 + self.below(4) {
            let at = self.below(out.len() + 1);
            match self.below(6) {
                0 if !out.is_empty() => {
                    let i = at.min(out.len() - 1);
                    out[i] ^= 1 << self.below(8);
                }
                1 if !out.is_empty() => {
                    let i = at.min(out.len() - 1);
                    out[i] = INTERESTING[self.below(INTERESTING.len())];
                }
                2 => {
                    let b = INTERESTING[self.below(INTERESTING.len())];
                    let n = 1 + self.below(8);
                    out.splice(at..at, std::iter::repeat_n(b, n));
                }
                3 => {
                    let end = (at + 1 + self.below(16)).min(out.len());
                    out.drain(at.min(end)..end);
                }
                4 => out.truncate(at),
                _ => {
                    let end = (at + 1 + self.below(32)).min(out.len());
                    let slice = out[at.min(end)..end].to_vec();
                    let to = self.below(out.len() + 1);
                    out.splice(to..to, slice);
                }
            }
        }
        out
    }
}
