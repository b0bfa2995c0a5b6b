//! Where the inference forward spends its time, and how much arithmetic it does there: nested
//! spans (a backbone block, a convolution, a transformer layer) with their wall time and the
//! matrix products they ran, collected by [`profiled`] for the profile bench
//! (`cargo bench -p se3et-model --bench profile`). Outside [`profiled`] a span costs one
//! thread-local read, so the spans stay in the code that users run.
//!
//! Spans are recorded on the thread that opens them (the caller of the forward); the work they
//! time may run on rayon's pool, which is what wall time should include.

use std::cell::RefCell;
use std::time::Instant;

use burn::prelude::*;

/// A matrix product `(m, k) · (k, n)` run `count` times in a span.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Gemm {
    /// `[m, k, n]`.
    pub shape: [usize; 3],
    /// Whether it ran on the thread pool (a product inside a parallel loop does not).
    pub parallel: bool,
    /// How many times it ran.
    pub count: usize,
}

impl Gemm {
    /// Floating-point operations of all its runs (a multiply and an add per term).
    pub fn flops(&self) -> f64 {
        let [m, k, n] = self.shape;
        2.0 * m as f64 * k as f64 * n as f64 * self.count as f64
    }
}

/// One span's totals over every time it was opened.
#[derive(Debug, Clone, PartialEq)]
pub struct Span {
    /// Its name after those of the spans around it, `/`-joined (`backbone/encoder2_1/conv`).
    pub path: String,
    /// Spans around it (0 for an outermost one).
    pub depth: usize,
    /// How many times it was opened.
    pub calls: usize,
    /// Wall time, spans inside it included, seconds.
    pub seconds: f64,
    /// The matrix products it ran itself (not those of spans inside it).
    pub gemms: Vec<Gemm>,
    /// Other arithmetic it counted itself (gathers, row sums, softmax), floating-point operations.
    pub other_flops: f64,
}

impl Span {
    /// Floating-point operations of its matrix products.
    pub fn gemm_flops(&self) -> f64 {
        self.gemms.iter().map(Gemm::flops).sum()
    }
}

/// The spans of one [`profiled`] call, in the order they were first opened.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Profile {
    /// Every span, parents before children.
    pub spans: Vec<Span>,
}

impl Profile {
    /// The spans directly inside `spans[index]`.
    pub fn children(&self, index: usize) -> impl Iterator<Item = &Span> + '_ {
        let parent = &self.spans[index];
        let prefix = format!("{}/", parent.path);
        self.spans
            .iter()
            .filter(move |s| s.depth == parent.depth + 1 && s.path.starts_with(&prefix))
    }

    /// Wall time of `spans[index]` outside the spans inside it, seconds.
    pub fn self_seconds(&self, index: usize) -> f64 {
        let inner: f64 = self.children(index).map(|s| s.seconds).sum();
        (self.spans[index].seconds - inner).max(0.0)
    }
}

struct Recorder {
    spans: Vec<Span>,
    /// Indices into `spans` of the open spans, outermost first.
    open: Vec<usize>,
}

thread_local! {
    static RECORDER: RefCell<Option<Recorder>> = const { RefCell::new(None) };
}

/// Runs `f` with span recording on for this thread and returns what was recorded; nested
/// calls record into the outermost one.
pub fn profiled<R>(f: impl FnOnce() -> R) -> (R, Profile) {
    let outermost = RECORDER.with_borrow_mut(|r| {
        if r.is_some() {
            return false;
        }
        *r = Some(Recorder {
            spans: Vec::new(),
            open: Vec::new(),
        });
        true
    });
    let out = f();
    let spans = if outermost {
        RECORDER
            .with_borrow_mut(Option::take)
            .map_or_else(Vec::new, |r| r.spans)
    } else {
        Vec::new()
    };
    (out, Profile { spans })
}

/// Whether spans are being recorded on this thread.
pub fn enabled() -> bool {
    RECORDER.with_borrow(Option::is_some)
}

/// Runs `f` as the span `name`, inside the spans open on this thread.
pub fn span<R>(name: &str, f: impl FnOnce() -> R) -> R {
    let opened = RECORDER.with_borrow_mut(|r| {
        let r = r.as_mut()?;
        let (path, depth) = match r.open.last() {
            Some(&parent) => (format!("{}/{name}", r.spans[parent].path), r.open.len()),
            None => (name.to_string(), 0),
        };
        let index = match r.spans.iter().position(|s| s.path == path) {
            Some(i) => i,
            None => {
                r.spans.push(Span {
                    path,
                    depth,
                    calls: 0,
                    seconds: 0.0,
                    gemms: Vec::new(),
                    other_flops: 0.0,
                });
                r.spans.len() - 1
            }
        };
        r.open.push(index);
        Some(index)
    });
    let start = Instant::now();
    let out = f();
    if let Some(index) = opened {
        let seconds = start.elapsed().as_secs_f64();
        RECORDER.with_borrow_mut(|r| {
            if let Some(r) = r.as_mut() {
                r.open.pop();
                let span = &mut r.spans[index];
                span.calls += 1;
                span.seconds += seconds;
            }
        });
    }
    out
}

/// Adds to the innermost open span (if any) with the recorder's borrow held.
fn with_current(add: impl FnOnce(&mut Span)) {
    RECORDER.with_borrow_mut(|r| {
        if let Some(r) = r.as_mut()
            && let Some(&index) = r.open.last()
        {
            add(&mut r.spans[index]);
        }
    });
}

/// Counts a matrix product `(m, k) · (k, n)` run `count` times in the innermost open span.
pub fn gemm(shape: [usize; 3], parallel: bool, count: usize) {
    with_current(|span| {
        match span
            .gemms
            .iter_mut()
            .find(|g| g.shape == shape && g.parallel == parallel)
        {
            Some(g) => g.count += count,
            None => span.gemms.push(Gemm {
                shape,
                parallel,
                count,
            }),
        }
    });
}

/// `a.matmul(b)` (burn's batched product), counted in the open span: one `(m, k) · (k, n)`
/// product per batch entry (broadcast batch dimensions count once per output entry).
///
/// # Shapes
/// `a`: `[..., m, k]`, `b`: `[..., k, n]` -> `[..., m, n]`.
pub fn matmul<const D: usize>(a: Tensor<D>, b: Tensor<D>) -> Tensor<D> {
    if enabled() {
        let (da, db) = (a.dims(), b.dims());
        let batch = da[..D - 2]
            .iter()
            .zip(&db[..D - 2])
            .map(|(x, y)| *x.max(y))
            .product();
        gemm([da[D - 2], da[D - 1], db[D - 1]], true, batch);
    }
    a.matmul(b)
}

/// Counts `flops` operations other than matrix products in the innermost open span.
pub fn flops(flops: f64) {
    with_current(|span| span.other_flops += flops);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spans_nest_accumulate_and_cost_nothing_outside_profiled() {
        let work = || {
            span("outer", || {
                for _ in 0..3 {
                    span("inner", || gemm([2, 3, 4], true, 1));
                }
                gemm([5, 5, 5], false, 2);
                flops(10.0);
            })
        };
        work();
        assert!(!enabled());
        let ((), profile) = profiled(work);
        assert!(!enabled());
        let paths: Vec<_> = profile.spans.iter().map(|s| s.path.as_str()).collect();
        assert_eq!(paths, ["outer", "outer/inner"]);
        let (outer, inner) = (&profile.spans[0], &profile.spans[1]);
        assert_eq!((outer.calls, inner.calls), (1, 3));
        assert_eq!((outer.depth, inner.depth), (0, 1));
        assert_eq!(
            inner.gemms,
            [Gemm {
                shape: [2, 3, 4],
                parallel: true,
                count: 3
            }]
        );
        assert_eq!(inner.gemm_flops(), 3.0 * 48.0);
        assert_eq!(outer.gemm_flops(), 2.0 * 250.0);
        assert_eq!(outer.other_flops, 10.0);
        assert!(outer.seconds >= inner.seconds);
        assert_eq!(profile.children(0).count(), 1);
        assert!(profile.self_seconds(0) <= outer.seconds);
    }
}
