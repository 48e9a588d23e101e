//! Host-side random numbers for initialisation: Philox4x32-10 words, so a seed gives the same
//! network on every machine and every crate version.

use crate::backend::philox::{philox4x32_10, word_to_unit};

pub struct HostRng {
    key: u64,
    counter: u64,
    buf: [u32; 4],
    used: usize,
}

impl HostRng {
    pub fn new(seed: u64) -> Self {
        HostRng { key: seed, counter: 0, buf: [0; 4], used: 4 }
    }
    pub fn next_u32(&mut self) -> u32 {
        if self.used == 4 {
            let c = self.counter;
            self.buf =
                philox4x32_10([c as u32, (c >> 32) as u32, 0x1417, 0], [self.key as u32, (self.key >> 32) as u32]);
            self.counter += 1;
            self.used = 0;
        }
        self.used += 1;
        self.buf[self.used - 1]
    }
    /// Uniform in (0, 1).
    pub fn unit(&mut self) -> f64 {
        word_to_unit(self.next_u32())
    }
    /// Uniform in (−a, a).
    pub fn symmetric(&mut self, a: f64) -> f64 {
        a * (2.0 * self.unit() - 1.0)
    }
    /// Standard normal (Box–Muller on two draws).
    pub fn normal(&mut self) -> f64 {
        let (u1, u2) = (self.unit(), self.unit());
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
    /// The generator's position (for checkpoints): key and counter.
    pub fn position(&self) -> (u64, u64, usize) {
        (self.key, self.counter, self.used)
    }
    /// A generator at a saved [`HostRng::position`].
    pub fn restore(key: u64, counter: u64, used: usize) -> Self {
        let mut r = HostRng::new(key);
        if used < 4 && counter > 0 {
            // refill the block the position points into, then skip what was used
            r.counter = counter - 1;
            r.used = 4;
            r.next_u32();
            r.used = used;
        }
        r.counter = counter;
        r
    }
    /// A generator for a named sub-stream (independent of draw order elsewhere).
    pub fn fork(&mut self, tag: u64) -> HostRng {
        HostRng::new(self.key.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ tag.wrapping_add(self.next_u32() as u64))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn restore_continues_the_stream() {
        let mut a = HostRng::new(9);
        for round in 0..9 {
            let (k, c, u) = a.position();
            let mut b = HostRng::restore(k, c, u);
            for _ in 0..=round {
                assert_eq!(a.next_u32(), b.next_u32(), "round {round} at position {c}/{u}");
            }
        }
    }
}
