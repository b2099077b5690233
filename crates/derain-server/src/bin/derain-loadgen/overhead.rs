//! The sequential HTTP overhead: the core (one thread) and one HTTP client take turns, and each
//! reply's `server-timing` says where the HTTP path's extra time went.
//!
//! On a shared machine the speed drifts between stages run minutes apart (the table's overhead
//! row moved by ±8 points between runs); alternating puts each pair seconds apart. The HTTP path
//! does more than the core stage: it hands the frame to a worker thread and back, encodes the
//! reply, and moves the bytes through sockets and HTTP. So each round also splits the HTTP
//! frames' time into the worker's work (decode + networks, what the core stage times), the
//! encoding, the wait in the queue, and what is left outside the worker.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use anyhow::bail;
use derain_core::Pipeline;
use derain_server::frame::FrameTimings;

use crate::{core_stage, http_stage, Workload};

/// One HTTP frame's time: the server's own account of it (`server-timing`, ms) and the rest of
/// what the client waited.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct FrameBreakdown {
    /// Waiting in the queue until a worker took the frame.
    pub queue: f64,
    /// Decoding, preparing, deraining and both steering runs: what the core stage times.
    pub work: f64,
    /// Encoding the derained frame for the reply.
    pub encode: f64,
    /// The client's latency minus all of the above: sockets, HTTP, waking the worker and the
    /// connection's task.
    pub outside: f64,
}

impl FrameBreakdown {
    /// From a `server-timing` value as the server writes it
    /// ([`FrameTimings::from_server_timing`] reads it) and the client's latency; None when the
    /// value does not read back.
    pub fn parse(server_timing: &str, latency: Duration) -> Option<FrameBreakdown> {
        let timings = FrameTimings::from_server_timing(server_timing)?;
        let ms = |d: Duration| d.as_secs_f64() * 1e3;
        let (queue, encode) = (ms(timings.queue), ms(timings.encode));
        let total: f64 = timings.stages().iter().map(|&(_, d)| ms(d)).sum();
        let work = total - queue - encode;
        Some(FrameBreakdown {
            queue,
            work,
            encode,
            outside: ms(latency) - total,
        })
    }
}

/// Each part's median over `frames`, in ms (NaN for none).
pub fn median_breakdown(frames: &[FrameBreakdown]) -> FrameBreakdown {
    let median_of = |part: fn(&FrameBreakdown) -> f64| {
        let mut values: Vec<f64> = frames.iter().map(part).collect();
        median(&mut values)
    };
    FrameBreakdown {
        queue: median_of(|f| f.queue),
        work: median_of(|f| f.work),
        encode: median_of(|f| f.encode),
        outside: median_of(|f| f.outside),
    }
}

fn median(values: &mut [f64]) -> f64 {
    values.sort_by(f64::total_cmp);
    match values.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => values[n / 2],
        n => (values[n / 2 - 1] + values[n / 2]) / 2.0,
    }
}

/// Runs the rounds and prints each one and the summary.
pub async fn overhead_rounds(
    pipeline: &Arc<Pipeline>,
    addr: SocketAddr,
    frames: &Arc<Workload>,
    per_round: usize,
    rounds: usize,
    cap: Duration,
) -> anyhow::Result<()> {
    println!(
        "\n| round | core p50 ms | HTTP POST p50 ms | overhead | HTTP frames' medians: work | encode | queue | outside the worker |"
    );
    println!("|---:|---:|---:|---:|---:|---:|---:|---:|");
    let (mut core_p50s, mut http_p50s) = (Vec::with_capacity(rounds), Vec::with_capacity(rounds));
    let mut breakdowns = Vec::new();
    for round in 1..=rounds {
        let core = core_stage(pipeline, frames, 1, per_round, cap).await?;
        let http = http_stage(addr, frames, 1, per_round, cap).await?;
        if core.frames() == 0 || http.frames() == 0 || http.tally.errors > 0 {
            bail!(
                "overhead round {round}: {} core frames, {} HTTP frames, {} HTTP errors",
                core.frames(),
                http.frames(),
                http.tally.errors
            );
        }
        let (core_p50, http_p50) = (core.percentile(0.5), http.percentile(0.5));
        let parts = median_breakdown(&http.tally.breakdowns);
        println!(
            "| {round} | {core_p50:.2} | {http_p50:.2} | {:+.1}% | {:.2} | {:.2} | {:.3} | {:.2} |",
            (http_p50 / core_p50 - 1.0) * 100.0,
            parts.work,
            parts.encode,
            parts.queue,
            parts.outside
        );
        core_p50s.push(core_p50);
        http_p50s.push(http_p50);
        breakdowns.extend(http.tally.breakdowns);
    }
    let summary = overhead_summary(&core_p50s, &http_p50s);
    println!(
        "sequential HTTP overhead over {rounds} alternating rounds: {:+.1}% of the best p50s ({:.2} vs {:.2} ms), median of the rounds {:+.1}%",
        summary.best_percent, summary.best_http_ms, summary.best_core_ms, summary.median_percent
    );
    let parts = median_breakdown(&breakdowns);
    println!(
        "the HTTP frames' medians over all rounds ({} frames with server-timing): work {:.2} ms (the core's p50s: median {:.2}), encode {:.2}, queue {:.3}, outside the worker {:.2}",
        breakdowns.len(),
        parts.work,
        median(&mut core_p50s),
        parts.encode,
        parts.queue,
        parts.outside
    );
    Ok(())
}

/// The overhead of the rounds: best (lowest) p50 of each side, and the median of the per-round
/// ratios, in percent of the core's time.
#[derive(Debug, PartialEq)]
pub struct OverheadSummary {
    pub best_core_ms: f64,
    pub best_http_ms: f64,
    pub best_percent: f64,
    pub median_percent: f64,
}

pub fn overhead_summary(core_p50s: &[f64], http_p50s: &[f64]) -> OverheadSummary {
    let best = |values: &[f64]| values.iter().copied().fold(f64::INFINITY, f64::min);
    let (best_core_ms, best_http_ms) = (best(core_p50s), best(http_p50s));
    let mut ratios: Vec<f64> = core_p50s
        .iter()
        .zip(http_p50s)
        .map(|(core, http)| (http / core - 1.0) * 100.0)
        .collect();
    OverheadSummary {
        best_core_ms,
        best_http_ms,
        best_percent: (best_http_ms / best_core_ms - 1.0) * 100.0,
        median_percent: median(&mut ratios),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overhead_is_the_best_p50s_and_the_median_of_the_rounds() {
        let summary = overhead_summary(&[20.0, 22.0, 21.0], &[21.0, 22.0, 23.1]);
        assert_eq!(summary.best_core_ms, 20.0);
        assert_eq!(summary.best_http_ms, 21.0);
        assert!((summary.best_percent - 5.0).abs() < 1e-9);
        // rounds: +5%, 0%, +10%: the median is +5%
        assert!((summary.median_percent - 5.0).abs() < 1e-9);
        let even = overhead_summary(&[10.0, 10.0], &[11.0, 10.0]);
        assert!((even.median_percent - 5.0).abs() < 1e-9);
        assert!(overhead_summary(&[], &[]).median_percent.is_nan());
    }

    #[test]
    fn a_server_timing_splits_into_work_encode_queue_and_the_rest() {
        let header = "queue;dur=0.500, decode;dur=2.000, preprocess;dur=1.000, derain;dur=10.000, \
                      steer_derained;dur=0.750, steer_raw;dur=0.250, encode;dur=0.600";
        let breakdown = FrameBreakdown::parse(header, Duration::from_micros(16_100)).unwrap();
        assert!((breakdown.queue - 0.5).abs() < 1e-9);
        assert!((breakdown.work - 14.0).abs() < 1e-9);
        assert!((breakdown.encode - 0.6).abs() < 1e-9);
        assert!((breakdown.outside - 1.0).abs() < 1e-9, "{breakdown:?}");
    }

    #[test]
    fn the_servers_own_header_parses() {
        let timings = FrameTimings {
            queue: Duration::from_micros(30),
            derain: Duration::from_millis(9),
            encode: Duration::from_micros(450),
            ..Default::default()
        };
        let breakdown =
            FrameBreakdown::parse(&timings.server_timing(), Duration::from_millis(10)).unwrap();
        assert!((breakdown.work - 9.0).abs() < 1e-9);
        assert!((breakdown.encode - 0.45).abs() < 1e-9);
        assert!((breakdown.outside - 0.52).abs() < 1e-9, "{breakdown:?}");
    }

    #[test]
    fn headers_without_queue_or_encode_or_numbers_are_not_breakdowns() {
        let latency = Duration::from_millis(10);
        for bad in [
            "",
            "derain;dur=9",
            "queue;dur=0.1, derain;dur=9",
            "queue;dur=0.1, encode;dur=x",
            "queue;dur=0.1, encode",
            "queue;dur=-1, encode;dur=0.5",
        ] {
            assert_eq!(FrameBreakdown::parse(bad, latency), None, "{bad:?}");
        }
    }

    #[test]
    fn medians_are_taken_part_by_part() {
        let frame = |work: f64, outside: f64| FrameBreakdown {
            work,
            outside,
            ..Default::default()
        };
        let parts = median_breakdown(&[frame(3.0, 0.1), frame(1.0, 0.3), frame(2.0, 0.2)]);
        assert_eq!((parts.work, parts.outside), (2.0, 0.2));
        assert!(median_breakdown(&[]).work.is_nan());
    }
}
