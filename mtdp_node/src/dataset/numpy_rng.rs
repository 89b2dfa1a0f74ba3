//! numpy's `np.random.default_rng(seed)` (SeedSequence + PCG64) and the draws behind
//! `Generator.choice(n, size, replace=False)`, reimplemented so that the train / validation split
//! picks the very episodes diffusion_policy's `get_val_mask` / `downsample_mask` pick for the same
//! seed. Only the *set* of chosen indices is reproduced (numpy's final shuffle of the chosen
//! indices changes their order, not the set, and the masks only use the set).
//!
//! The pieces, as numpy 1.17+ defines them: SeedSequence's hash mixing of the seed's 32-bit words
//! into a 4-word pool and its `generate_state(4, uint64)`; PCG64 (128-bit LCG, XSL-RR output);
//! 32-bit draws that use the two halves of a 64-bit output in turn; Lemire's bounded integers;
//! Floyd's sampling, or a partial Fisher-Yates "tail shuffle" for large populations.

const INIT_A: u32 = 0x43b0_d7e5;
const MULT_A: u32 = 0x931e_8875;
const INIT_B: u32 = 0x8b51_f9dd;
const MULT_B: u32 = 0x58f3_8ded;
const MIX_MULT_L: u32 = 0xca01_f9dd;
const MIX_MULT_R: u32 = 0x4973_f715;
const XSHIFT: u32 = 16;
const POOL_SIZE: usize = 4;
const PCG_MULT: u128 = 0x2360_ed05_1fc6_5da4_4385_df64_9fcc_f645;

fn hashmix(value: u32, hash_const: &mut u32) -> u32 {
    let mut v = value ^ *hash_const;
    *hash_const = hash_const.wrapping_mul(MULT_A);
    v = v.wrapping_mul(*hash_const);
    v ^ (v >> XSHIFT)
}

fn mix(x: u32, y: u32) -> u32 {
    let r = MIX_MULT_L
        .wrapping_mul(x)
        .wrapping_sub(MIX_MULT_R.wrapping_mul(y));
    r ^ (r >> XSHIFT)
}

/// `SeedSequence(seed).generate_state(4, np.uint64)`.
fn seed_sequence_state(seed: u64) -> [u64; 4] {
    // the seed as little-endian 32-bit words (0 is one word)
    let mut entropy = vec![seed as u32];
    if seed >> 32 != 0 {
        entropy.push((seed >> 32) as u32);
    }
    let mut pool = [0u32; POOL_SIZE];
    let mut hc = INIT_A;
    for (i, p) in pool.iter_mut().enumerate() {
        *p = hashmix(entropy.get(i).copied().unwrap_or(0), &mut hc);
    }
    for src in 0..POOL_SIZE {
        for dst in 0..POOL_SIZE {
            if src != dst {
                pool[dst] = mix(pool[dst], hashmix(pool[src], &mut hc));
            }
        }
    }
    // entropy longer than the pool never happens for a u64 seed
    let mut words = [0u32; 8];
    let mut hb = INIT_B;
    for (i, w) in words.iter_mut().enumerate() {
        let mut v = pool[i % POOL_SIZE] ^ hb;
        hb = hb.wrapping_mul(MULT_B);
        v = v.wrapping_mul(hb);
        *w = v ^ (v >> XSHIFT);
    }
    let mut out = [0u64; 4];
    for (i, o) in out.iter_mut().enumerate() {
        *o = u64::from(words[2 * i]) | (u64::from(words[2 * i + 1]) << 32);
    }
    out
}

/// numpy's `Generator(PCG64(seed))`, as far as bounded integers go.
pub struct NumpyRng {
    state: u128,
    inc: u128,
    /// The high half of the last 64-bit output, not yet used by a 32-bit draw.
    pending32: Option<u32>,
}

impl NumpyRng {
    /// `np.random.default_rng(seed)`.
    pub fn new(seed: u64) -> Self {
        let s = seed_sequence_state(seed);
        let initstate = (u128::from(s[0]) << 64) | u128::from(s[1]);
        let initseq = (u128::from(s[2]) << 64) | u128::from(s[3]);
        let mut r = Self {
            state: 0,
            inc: (initseq << 1) | 1,
            pending32: None,
        };
        r.step();
        r.state = r.state.wrapping_add(initstate);
        r.step();
        r
    }

    fn step(&mut self) {
        self.state = self.state.wrapping_mul(PCG_MULT).wrapping_add(self.inc);
    }

    /// One 64-bit output (`bit_generator.random_raw()`).
    pub fn next_u64(&mut self) -> u64 {
        self.step();
        let hi = (self.state >> 64) as u64;
        let lo = self.state as u64;
        (hi ^ lo).rotate_right((self.state >> 122) as u32)
    }

    fn next_u32(&mut self) -> u32 {
        if let Some(v) = self.pending32.take() {
            return v;
        }
        let v = self.next_u64();
        self.pending32 = Some((v >> 32) as u32);
        v as u32
    }

    /// A uniform integer in `[0, max]` (numpy's `random_bounded_uint64(.., 0, max, 0, false)`).
    pub fn bounded(&mut self, max: u64) -> u64 {
        if max == 0 {
            0
        } else if max <= u64::from(u32::MAX) {
            if max == u64::from(u32::MAX) {
                return u64::from(self.next_u32());
            }
            let excl = max as u32 + 1;
            let mut m = u64::from(self.next_u32()) * u64::from(excl);
            let mut left = m as u32;
            if left < excl {
                let threshold = (u32::MAX - max as u32) % excl;
                while left < threshold {
                    m = u64::from(self.next_u32()) * u64::from(excl);
                    left = m as u32;
                }
            }
            m >> 32
        } else if max == u64::MAX {
            self.next_u64()
        } else {
            let excl = max + 1;
            let mut m = u128::from(self.next_u64()) * u128::from(excl);
            let mut left = m as u64;
            if left < excl {
                let threshold = (u64::MAX - max) % excl;
                while left < threshold {
                    m = u128::from(self.next_u64()) * u128::from(excl);
                    left = m as u64;
                }
            }
            (m >> 64) as u64
        }
    }

    /// The set chosen by `choice(pop, size, replace=False)`, sorted ascending.
    /// Requires `size <= pop`.
    pub fn choice_set(&mut self, pop: usize, size: usize) -> Vec<usize> {
        assert!(size <= pop, "choice_set: size {size} > population {pop}");
        let mut chosen: Vec<usize> = if pop > 10_000 && size > pop / 50 {
            // tail shuffle: Fisher-Yates on the last `size` slots
            let mut idx: Vec<usize> = (0..pop).collect();
            let first = (pop - size).max(1);
            for i in (first..pop).rev() {
                let j = self.bounded(i as u64) as usize;
                idx.swap(i, j);
            }
            idx[pop - size..].to_vec()
        } else {
            // Floyd's algorithm
            let mut set = std::collections::HashSet::with_capacity(size);
            let mut out = Vec::with_capacity(size);
            for j in pop - size..pop {
                let v = self.bounded(j as u64) as usize;
                let pick = if set.contains(&v) { j } else { v };
                set.insert(pick);
                out.push(pick);
            }
            out
        };
        chosen.sort_unstable();
        chosen
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_numpy_1_26() {
        // np.random.PCG64(42).random_raw(3)
        let mut r = NumpyRng::new(42);
        let raw: Vec<u64> = (0..3).map(|_| r.next_u64()).collect();
        assert_eq!(
            raw,
            [
                14276969152011380360,
                8095878257575067585,
                15838336090824644132
            ]
        );
        // sorted(np.random.default_rng(42).choice(10, 3, replace=False))
        assert_eq!(NumpyRng::new(42).choice_set(10, 3), [0, 6, 9]);
    }

    #[test]
    fn choice_set_is_a_set_of_the_requested_size() {
        let mut r = NumpyRng::new(7);
        for (pop, size) in [(10, 3), (10, 10), (20_000, 2_000), (1, 0)] {
            let s = r.choice_set(pop, size);
            assert_eq!(s.len(), size);
            assert!(s.windows(2).all(|w| w[0] < w[1]));
            assert!(s.iter().all(|&i| i < pop));
        }
    }
}
