//! The AMX path: `tdpbf16ps` on 2 x 2 accumulator tiles (see the module docs of `gemm`).
//!
//! Tile registers: `tmm0..tmm3` accumulate a 32 x 32 block of `C` (`tmm0` top left, `tmm1`
//! top right, `tmm2` bottom left, `tmm3` bottom right), `tmm4`/`tmm5` hold the two row tiles
//! of `A`, `tmm6`/`tmm7` the two pair tiles of `B`. All eight are configured as 16 rows of 64
//! bytes. The tile instructions are inline assembly (stable Rust has no AMX intrinsics).

use std::arch::asm;

use super::bf16::{mask16, pack_a_tile, pack_b, TILE};
use super::{with_scratch, Shape};

/// `arch_prctl` code asking for permission to use an extended state component.
const ARCH_REQ_XCOMP_PERM: libc::c_long = 0x1023;
/// The extended state component of the tile data.
const XFEATURE_XTILEDATA: libc::c_long = 18;

/// Whether the CPU has AMX-TILE and AMX-BF16 and the kernel lets this process use them
/// (asks for the permission; called once per process by `gemm::detected`).
pub(super) fn usable() -> bool {
    // SAFETY: `cpuid` exists on every x86_64 CPU; leaf 0 reports the highest basic leaf, and
    // leaf 7 is only read when it exists. (Older compilers mark the intrinsic unsafe.)
    #[allow(unused_unsafe)]
    let edx = unsafe {
        if std::arch::x86_64::__cpuid(0).eax < 7 {
            return false;
        }
        std::arch::x86_64::__cpuid_count(7, 0).edx
    };
    let (amx_bf16, amx_tile) = (edx & (1 << 22) != 0, edx & (1 << 24) != 0);
    if !(amx_bf16 && amx_tile) {
        return false;
    }
    // SAFETY: ARCH_REQ_XCOMP_PERM only extends the extended states this process may use; it
    // takes two integer arguments and touches no memory of ours.
    let r = unsafe {
        libc::syscall(
            libc::SYS_arch_prctl,
            ARCH_REQ_XCOMP_PERM,
            XFEATURE_XTILEDATA,
        )
    };
    r == 0
}

/// The operand of `ldtilecfg` (palette 1).
#[repr(C, align(64))]
pub(super) struct TileConfig {
    palette: u8,
    start_row: u8,
    reserved: [u8; 14],
    colsb: [u16; 16],
    rows: [u8; 16],
}

/// Tiles 0..8 as 16 rows of 64 bytes.
pub(super) const CONFIG: TileConfig = {
    let mut colsb = [0u16; 16];
    let mut rows = [0u8; 16];
    let mut i = 0;
    while i < 8 {
        colsb[i] = 64;
        rows[i] = 16;
        i += 1;
    }
    TileConfig {
        palette: 1,
        start_row: 0,
        reserved: [0; 14],
        colsb,
        rows,
    }
};

/// Loads [`CONFIG`] on this thread; [`release`] undoes it.
///
/// # Safety
/// The CPU must have AMX and the process the tile permission ([`usable`] returned true).
#[inline]
pub(super) unsafe fn configure() {
    let cfg = &CONFIG;
    // SAFETY: `cfg` is a valid, 64-byte aligned palette-1 configuration; AMX is usable by the
    // contract. `ldtilecfg` only reads the 64 bytes.
    unsafe { asm!("ldtilecfg [{cfg}]", cfg = in(reg) cfg, options(nostack, readonly)) };
}

/// Returns the tile registers to their initial state (and the thread to a small XSAVE area).
///
/// # Safety
/// As for [`configure`].
#[inline]
pub(super) unsafe fn release() {
    // SAFETY: AMX is usable by the contract; `tilerelease` touches no memory.
    unsafe { asm!("tilerelease", options(nostack, nomem)) };
}

/// One kernel call: `C` block of `16 MT x 16 NT` f32 (`MT`, `NT` from the kernel's name)
/// loaded (`load`) or zeroed, plus the sum over `kt` K tiles of the row tiles at `a0` (and
/// `a1`, the next 16 rows) times the pair tiles at `b0` (and `b1`, the next 16 columns), stored
/// back. Each pointer walks `kt` consecutive tiles.
///
/// The kernels' contract: the tiles are configured with [`CONFIG`] on this thread; the `a*` /
/// `b*` pointers a kernel uses are readable for `kt >= 1` tiles; `c` is readable (if `load`)
/// and writable for the block's rows at row stride `ldc` bytes.
struct Block {
    a0: *const u16,
    a1: *const u16,
    b0: *const u16,
    b1: *const u16,
    kt: usize,
    c: *mut f32,
    ldc: usize,
    load: bool,
}

/// 32 x 32 block: four accumulators, two row tiles, two pair tiles.
///
/// # Safety
/// See [`Block`].
#[inline]
unsafe fn kernel_2x2(p: &Block) {
    // SAFETY: by the contract of `Block`; the asm touches only the tiles it declares, the
    // tiles of `A` / `B` it is given and the `C` block.
    unsafe {
        asm!(
            "test {load:e}, {load:e}",
            "jz 3f",
            "tileloadd tmm0, [{c} + {ldc}*1]",
            "tileloadd tmm1, [{c} + {ldc}*1 + 64]",
            "tileloadd tmm2, [{c2} + {ldc}*1]",
            "tileloadd tmm3, [{c2} + {ldc}*1 + 64]",
            "jmp 2f",
            "3:",
            "tilezero tmm0",
            "tilezero tmm1",
            "tilezero tmm2",
            "tilezero tmm3",
            "2:",
            "tileloadd tmm4, [{a0} + {s}*1]",
            "tileloadd tmm6, [{b0} + {s}*1]",
            "tdpbf16ps tmm0, tmm4, tmm6",
            "tileloadd tmm7, [{b1} + {s}*1]",
            "tdpbf16ps tmm1, tmm4, tmm7",
            "tileloadd tmm5, [{a1} + {s}*1]",
            "tdpbf16ps tmm2, tmm5, tmm6",
            "tdpbf16ps tmm3, tmm5, tmm7",
            "add {a0}, 1024",
            "add {a1}, 1024",
            "add {b0}, 1024",
            "add {b1}, 1024",
            "dec {n}",
            "jnz 2b",
            "tilestored [{c} + {ldc}*1], tmm0",
            "tilestored [{c} + {ldc}*1 + 64], tmm1",
            "tilestored [{c2} + {ldc}*1], tmm2",
            "tilestored [{c2} + {ldc}*1 + 64], tmm3",
            load = in(reg) p.load as u32,
            c = in(reg) p.c,
            c2 = in(reg) p.c.wrapping_byte_add(16 * p.ldc),
            ldc = in(reg) p.ldc,
            a0 = inout(reg) p.a0 => _,
            a1 = inout(reg) p.a1 => _,
            b0 = inout(reg) p.b0 => _,
            b1 = inout(reg) p.b1 => _,
            n = inout(reg) p.kt => _,
            s = in(reg) 64usize,
            out("tmm0") _,
            out("tmm1") _,
            out("tmm2") _,
            out("tmm3") _,
            out("tmm4") _,
            out("tmm5") _,
            out("tmm6") _,
            out("tmm7") _,
            options(nostack),
        )
    };
}

/// 32 x 16 block.
///
/// # Safety
/// See [`Block`].
#[inline]
unsafe fn kernel_2x1(p: &Block) {
    // SAFETY: by the contract of `Block`; the asm touches only the tiles it declares, the
    // tiles of `A` / `B` it is given and the `C` block.
    unsafe {
        asm!(
            "test {load:e}, {load:e}",
            "jz 3f",
            "tileloadd tmm0, [{c} + {ldc}*1]",
            "tileloadd tmm2, [{c2} + {ldc}*1]",
            "jmp 2f",
            "3:",
            "tilezero tmm0",
            "tilezero tmm2",
            "2:",
            "tileloadd tmm4, [{a0} + {s}*1]",
            "tileloadd tmm6, [{b0} + {s}*1]",
            "tdpbf16ps tmm0, tmm4, tmm6",
            "tileloadd tmm5, [{a1} + {s}*1]",
            "tdpbf16ps tmm2, tmm5, tmm6",
            "add {a0}, 1024",
            "add {a1}, 1024",
            "add {b0}, 1024",
            "dec {n}",
            "jnz 2b",
            "tilestored [{c} + {ldc}*1], tmm0",
            "tilestored [{c2} + {ldc}*1], tmm2",
            load = in(reg) p.load as u32,
            c = in(reg) p.c,
            c2 = in(reg) p.c.wrapping_byte_add(16 * p.ldc),
            ldc = in(reg) p.ldc,
            a0 = inout(reg) p.a0 => _,
            a1 = inout(reg) p.a1 => _,
            b0 = inout(reg) p.b0 => _,
            n = inout(reg) p.kt => _,
            s = in(reg) 64usize,
            out("tmm0") _,
            out("tmm1") _,
            out("tmm2") _,
            out("tmm3") _,
            out("tmm4") _,
            out("tmm5") _,
            out("tmm6") _,
            out("tmm7") _,
            options(nostack),
        )
    };
}

/// 16 x 32 block.
///
/// # Safety
/// See [`Block`].
#[inline]
unsafe fn kernel_1x2(p: &Block) {
    // SAFETY: by the contract of `Block`; the asm touches only the tiles it declares, the
    // tiles of `A` / `B` it is given and the `C` block.
    unsafe {
        asm!(
            "test {load:e}, {load:e}",
            "jz 3f",
            "tileloadd tmm0, [{c} + {ldc}*1]",
            "tileloadd tmm1, [{c} + {ldc}*1 + 64]",
            "jmp 2f",
            "3:",
            "tilezero tmm0",
            "tilezero tmm1",
            "2:",
            "tileloadd tmm4, [{a0} + {s}*1]",
            "tileloadd tmm6, [{b0} + {s}*1]",
            "tdpbf16ps tmm0, tmm4, tmm6",
            "tileloadd tmm7, [{b1} + {s}*1]",
            "tdpbf16ps tmm1, tmm4, tmm7",
            "add {a0}, 1024",
            "add {b0}, 1024",
            "add {b1}, 1024",
            "dec {n}",
            "jnz 2b",
            "tilestored [{c} + {ldc}*1], tmm0",
            "tilestored [{c} + {ldc}*1 + 64], tmm1",
            load = in(reg) p.load as u32,
            c = in(reg) p.c,
            ldc = in(reg) p.ldc,
            a0 = inout(reg) p.a0 => _,
            b0 = inout(reg) p.b0 => _,
            b1 = inout(reg) p.b1 => _,
            n = inout(reg) p.kt => _,
            s = in(reg) 64usize,
            out("tmm0") _,
            out("tmm1") _,
            out("tmm2") _,
            out("tmm3") _,
            out("tmm4") _,
            out("tmm5") _,
            out("tmm6") _,
            out("tmm7") _,
            options(nostack),
        )
    };
}

/// 16 x 16 block.
///
/// # Safety
/// See [`Block`].
#[inline]
unsafe fn kernel_1x1(p: &Block) {
    // SAFETY: by the contract of `Block`; the asm touches only the tiles it declares, the
    // tiles of `A` / `B` it is given and the `C` block.
    unsafe {
        asm!(
            "test {load:e}, {load:e}",
            "jz 3f",
            "tileloadd tmm0, [{c} + {ldc}*1]",
            "jmp 2f",
            "3:",
            "tilezero tmm0",
            "2:",
            "tileloadd tmm4, [{a0} + {s}*1]",
            "tileloadd tmm6, [{b0} + {s}*1]",
            "tdpbf16ps tmm0, tmm4, tmm6",
            "add {a0}, 1024",
            "add {b0}, 1024",
            "dec {n}",
            "jnz 2b",
            "tilestored [{c} + {ldc}*1], tmm0",
            load = in(reg) p.load as u32,
            c = in(reg) p.c,
            ldc = in(reg) p.ldc,
            a0 = inout(reg) p.a0 => _,
            b0 = inout(reg) p.b0 => _,
            n = inout(reg) p.kt => _,
            s = in(reg) 64usize,
            out("tmm0") _,
            out("tmm1") _,
            out("tmm2") _,
            out("tmm3") _,
            out("tmm4") _,
            out("tmm5") _,
            out("tmm6") _,
            out("tmm7") _,
            options(nostack),
        )
    };
}

/// K tiles per chunk: the A block and the B pair of a chunk stay in L1.
const KC_TILES: usize = 8;
/// Row tiles of an A block times its K tiles, at most (24 KiB of bf16).
const A_BLOCK_TILES: usize = 24;

/// Copies rows `0..rows`, columns `0..cols` of a result block (row stride 32 f32) at `src`
/// into `C` at `dst` (row stride `ldc`).
///
/// # Safety
/// `src` readable for `rows` rows of `cols` at stride 32; `dst` writable for `rows` rows of
/// `cols` values at row stride `ldc`; cols <= 32.
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn flush(src: *const f32, dst: *mut f32, ldc: usize, rows: usize, cols: usize) {
    use std::arch::x86_64::*;
    let m0 = mask16(cols);
    let m1 = mask16(cols.saturating_sub(16));
    for r in 0..rows {
        // SAFETY: row r < rows of both blocks; the masks keep the columns below `cols`.
        unsafe {
            let (s, d) = (src.add(32 * r), dst.add(r * ldc));
            _mm512_mask_storeu_ps(d, m0, _mm512_maskz_loadu_ps(m0, s));
            let v1 = _mm512_maskz_loadu_ps(m1, s.wrapping_add(16));
            _mm512_mask_storeu_ps(d.wrapping_add(16), m1, v1);
        }
    }
}

/// The inverse of [`flush`]: rows `0..rows` of the result block at `dst` (row stride 32) get
/// `C`'s columns `0..cols` (row stride `ldc`, at `src`) from column `off`, zero elsewhere.
/// An edge block then starts from `C` in the tiles exactly like a block the tiles load from
/// `C` directly: every sum is formed in one order wherever `C` lies in memory.
///
/// # Safety
/// `src` readable for `rows` rows of `cols` values at row stride `ldc`; `dst` writable for
/// `rows` rows of 32; off + cols <= 32.
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn fill(src: *const f32, dst: *mut f32, ldc: usize, rows: usize, cols: usize, off: usize) {
    use std::arch::x86_64::*;
    let m0 = mask16(cols);
    let m1 = mask16(cols.saturating_sub(16));
    for r in 0..rows {
        // SAFETY: row r < rows of both blocks; the masks keep the reads below `cols` and the
        // writes below off + cols <= 32.
        unsafe {
            let (s, d) = (src.add(r * ldc), dst.add(32 * r));
            _mm512_storeu_ps(d, _mm512_setzero_ps());
            _mm512_storeu_ps(d.add(16), _mm512_setzero_ps());
            _mm512_mask_storeu_ps(d.add(off), m0, _mm512_maskz_loadu_ps(m0, s));
            let v1 = _mm512_maskz_loadu_ps(m1, s.wrapping_add(16));
            _mm512_mask_storeu_ps(d.add(off).wrapping_add(16), m1, v1);
        }
    }
}

/// The A blocks of one call: K chunks of up to [`KC_TILES`] tiles, each split into blocks of
/// up to `mb` row tiles; block `(kb0, ib)` holds row tiles `ib .. ib + mh` and K tiles
/// `kb0 .. kb0 + kn`, tile `(t, l)` at `t * kn + l`.
#[derive(Clone, Copy)]
struct ABlock {
    kb0: usize,
    kn: usize,
    ib: usize,
    mh: usize,
}

impl ABlock {
    fn tiles(&self) -> usize {
        self.mh * self.kn
    }
}

/// `C (+)= op(A) op(B)` on the tile unit.
///
/// Blocking: K in chunks of [`KC_TILES`] tiles; per chunk, A blocks of up to 8 row tiles (as
/// many as keep the block in L1), each swept over all column pairs of `B`, the B pair reused
/// by every 32-row kernel of the block. The next A block is packed (into the other of two
/// buffers) a few tiles after each kernel call, which spreads its reads from memory over the
/// sweep instead of stalling the tile unit for a whole block. `C` rows that start on a cache
/// line are loaded and stored by the tiles themselves; for that, the columns are shifted by
/// `lead` so that every column block starts on a line. Edge blocks and unaligned `C` go
/// through a small buffer.
///
/// # Safety
/// [`usable`] returned true and the CPU has AVX-512 BF16; the slices hold the operands of `s`
/// as checked by `gemm`; `s.m, s.n, s.k >= 1`.
pub(super) unsafe fn gemm(s: &Shape, a: &[f32], b: &[f32], c: &mut [f32]) {
    let (m, n) = (s.m, s.n);
    let cp = c.as_mut_ptr();
    // tiles can move whole rows of C when the rows start on cache lines
    let line_rows = (s.ldc * 4).is_multiple_of(64);
    let lead = if line_rows { (cp as usize / 4) % 16 } else { 0 };
    let (kt, mt_all, nt_all) = (s.k.div_ceil(32), m.div_ceil(16), (n + lead).div_ceil(16));
    let kc = kt.min(KC_TILES);
    let mb = ((A_BLOCK_TILES / kc).clamp(2, 8)) & !1;
    let blocks = (0..kt).step_by(kc).flat_map(|kb0| {
        (0..mt_all).step_by(mb).map(move |ib| ABlock {
            kb0,
            kn: (kt - kb0).min(kc),
            ib,
            mh: (mt_all - ib).min(mb),
        })
    });
    let a_tiles = mb * kc;
    let b_bytes = nt_all * kt * TILE * 2;
    with_scratch(|sa, sb| {
        let bp = sb.get(b_bytes).cast::<u16>();
        let ap = sa.get(2 * a_tiles * TILE * 2 + 32 * 32 * 4).cast::<u16>();
        // SAFETY: the result block follows the two A buffers in `ap` (64-byte aligned).
        let out = unsafe { ap.add(2 * a_tiles * TILE) }.cast::<f32>();
        let buf = |i: usize| ap.wrapping_add((i % 2) * a_tiles * TILE);
        // packs tile q (in storage order of the source) of block `blk` into `dst`
        let pack = |blk: &ABlock, q: usize, dst: *mut u16| {
            let (t, l) = match s.ta {
                super::Trans::N => (q / blk.kn, q % blk.kn),
                super::Trans::T => (q % blk.mh, q / blk.mh),
            };
            let (r0, p0) = (16 * (blk.ib + t), 32 * (blk.kb0 + l));
            // SAFETY: AVX-512 BF16 is present by the contract; r0 < m and p0 < k (tile t of
            // the block's mh row tiles, K tile l of its kn); `dst` has room for the block.
            unsafe { pack_a_tile(s, a, r0, p0, dst.add((t * blk.kn + l) * TILE)) };
        };
        // SAFETY: as above, `b` holds op(B); `bp` has room for its nt_all * kt pair tiles.
        unsafe { pack_b(s, b, lead, bp) };
        let mut blocks = blocks.peekable();
        if let Some(first) = blocks.peek() {
            for q in 0..first.tiles() {
                pack(first, q, buf(0));
            }
        }
        // SAFETY: AMX is usable by the contract.
        unsafe { configure() };
        let mut bi = 0;
        while let Some(blk) = blocks.next() {
            let (cur, next) = (buf(bi), buf(bi + 1));
            let following = blocks.peek().copied();
            bi += 1;
            let ABlock { kb0, kn, ib, mh } = blk;
            // partial sums of earlier chunks are in C
            let load = s.accumulate || kb0 > 0;
            // the next block's tiles, spread over this block's kernel calls
            let calls = nt_all.div_ceil(2) * mh.div_ceil(2);
            let todo = following.map_or(0, |f| f.tiles());
            let per_call = todo.div_ceil(calls);
            let mut packed = 0;
            for jb in (0..nt_all).step_by(2) {
                let nt = (nt_all - jb).min(2);
                // virtual columns v0 .. v0 + 16 nt; real columns are v - lead
                let v0 = 16 * jb;
                let (c_lo, c_hi) = (v0.max(lead), (v0 + 16 * nt).min(n + lead));
                let (col_off, j0, cols) = (c_lo - v0, c_lo - lead, c_hi - c_lo);
                for t in (0..mh).step_by(2) {
                    let mt = (mh - t).min(2);
                    let i0 = 16 * (ib + t);
                    let rows = (m - i0).min(16 * mt);
                    let direct = line_rows && rows == 16 * mt && cols == 16 * nt;
                    // SAFETY: (i0, j0) is inside C: i0 < m, j0 < n.
                    let cb = unsafe { cp.add(i0 * s.ldc + j0) };
                    if load && !direct {
                        // SAFETY: rows i0 .. i0 + rows <= m and columns j0 .. j0 + cols <= n
                        // of C; `out` has 32 rows of 32 and col_off + cols <= 32.
                        unsafe { fill(cb, out, s.ldc, rows, cols, col_off) };
                    }
                    let blk = Block {
                        a0: cur.wrapping_add(t * kn * TILE),
                        a1: cur.wrapping_add((t + 1) * kn * TILE),
                        b0: bp.wrapping_add((jb * kt + kb0) * TILE),
                        b1: bp.wrapping_add(((jb + 1) * kt + kb0) * TILE),
                        kt: kn,
                        c: if direct { cb } else { out },
                        ldc: if direct { s.ldc * 4 } else { 32 * 4 },
                        load,
                    };
                    // SAFETY: tiles configured above; row tiles t (and t + 1 if mt == 2) of
                    // the block and pair tiles jb (and jb + 1 if nt == 2) were packed, kn K
                    // tiles each from kb0; the result goes to a whole 16 mt x 16 nt block of
                    // C whose rows start on cache lines (`direct`), or to `out`.
                    unsafe {
                        match (mt, nt) {
                            (2, 2) => kernel_2x2(&blk),
                            (2, _) => kernel_2x1(&blk),
                            (_, 2) => kernel_1x2(&blk),
                            _ => kernel_1x1(&blk),
                        }
                    }
                    if !direct {
                        // SAFETY: rows i0 .. i0 + rows <= m and columns j0 .. j0 + cols <= n
                        // of C; `out` holds the block, its column col_off first.
                        unsafe { flush(out.add(col_off), cb, s.ldc, rows, cols) };
                    }
                    if let Some(f) = &following {
                        let upto = (packed + per_call).min(todo);
                        for q in packed..upto {
                            pack(f, q, next);
                        }
                        packed = upto;
                    }
                }
            }
        }
        // SAFETY: as for `configure`.
        unsafe { release() };
    });
}

/// Runs `iters` rounds of four `tdpbf16ps` on registers only (the accumulators `tmm0..tmm3`
/// fed by `tmm4..tmm7`, all zero): the tile unit's peak, without memory traffic.
///
/// # Safety
/// As for [`configure`].
pub(super) unsafe fn peak_loop(iters: usize) {
    if iters == 0 {
        return;
    }
    // SAFETY: AMX is usable by the contract; the tiles are configured, zeroed, multiplied and
    // released inside the block, and no memory is touched but the configuration.
    unsafe {
        asm!(
            "ldtilecfg [{cfg}]",
            "tilezero tmm0",
            "tilezero tmm1",
            "tilezero tmm2",
            "tilezero tmm3",
            "tilezero tmm4",
            "tilezero tmm5",
            "tilezero tmm6",
            "tilezero tmm7",
            "2:",
            "tdpbf16ps tmm0, tmm4, tmm6",
            "tdpbf16ps tmm1, tmm4, tmm7",
            "tdpbf16ps tmm2, tmm5, tmm6",
            "tdpbf16ps tmm3, tmm5, tmm7",
            "dec {n}",
            "jnz 2b",
            "tilerelease",
            cfg = in(reg) &CONFIG,
            n = inout(reg) iters => _,
            out("tmm0") _,
            out("tmm1") _,
            out("tmm2") _,
            out("tmm3") _,
            out("tmm4") _,
            out("tmm5") _,
            out("tmm6") _,
            out("tmm7") _,
            options(nostack, readonly),
        )
    };
}
