//! A robot loop in a few dozen lines: send the arm's state and the instruction, wait for the
//! chunk, and execute its rows on the control ticks they were meant for: row `d` first, `d`
//! the ticks that passed since the chunk's frame was captured.
//!
//! ```sh
//! lmoe serve --backbone tiny &  lmoe camera &
//! cargo run -p lmoe-client --example robot_loop -- lmoe 5
//! ```
//! Arguments: the namespace (default `lmoe`) and the number of chunks (default 5).

use std::time::{Duration, Instant};

use lmoe_client::{monotonic_ns, ActQuery, ClientError, Peer, PolicyClient};
use lmoe_schema::Status;

fn main() -> Result<(), ClientError> {
    let mut args = std::env::args().skip(1);
    let namespace = args.next().unwrap_or_else(|| "lmoe".into());
    let chunks: usize = args.next().and_then(|n| n.parse().ok()).unwrap_or(5);
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error); // its config notice
    let peer = Peer::new(&namespace, "example-robot")?;
    let mut policy = PolicyClient::new(&peer)?;
    let period = Duration::from_millis(20); // a 50 Hz controller
    let mut joints = vec![0.0f32; 7]; // the tiny and default policies take 7 proprio values
    let mut done = 0;
    while done < chunks {
        let mut q = ActQuery::new("pick up the red block", &joints);
        q.action_period = Some(period);
        let id = match policy.send(&q) {
            Ok(id) => id,
            Err(ClientError::NoServer { .. }) => {
                std::thread::sleep(Duration::from_millis(200)); // no server yet
                continue;
            }
            Err(e) => return Err(e),
        };
        let reply = policy.wait_for(id, Duration::from_secs(10))?;
        if reply.status != Status::Ok {
            // no_frame until a camera publishes; any refusal says why.
            eprintln!("robot_loop: {}: {}", reply.status.name(), reply.chunk.error_text());
            std::thread::sleep(Duration::from_millis(200));
            continue;
        }
        let c = &reply.chunk;
        let rows = c.action_rows().map_err(|source| ClientError::Wire { what: "chunk", source })?;
        // Ticks consumed since the frame was captured: those rows are in the past.
        let d = (monotonic_ns().saturating_sub(c.stamps.capture_ns) / period.as_nanos() as u64) as usize;
        let start = Instant::now();
        for (k, row) in rows.iter().take(c.n_action_steps as usize).skip(d).enumerate() {
            std::thread::sleep((start + period * k as u32).saturating_duration_since(Instant::now()));
            let n = joints.len().min(row.len());
            joints[..n].copy_from_slice(&row[..n]); // the arm "executes" it
        }
        println!(
            "robot_loop: chunk {} from frame {} (expert {}), started at row {d}, arm at {:?}",
            done + 1,
            c.frame_sequence,
            c.experts[0],
            joints.iter().map(|v| (v * 100.0).round() / 100.0).collect::<Vec<_>>()
        );
        done += 1;
    }
    Ok(())
}
