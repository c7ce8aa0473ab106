//! The terminal keyboard: raw-mode key presses read on their own thread.
//!
//! [`Keyboard::start`] puts the terminal in raw mode (keys arrive one by one, unechoed;
//! output still goes line by line) and reads key presses on a thread of its own into a
//! channel, so the host loop never blocks on the terminal. Dropping the handle stops the
//! thread and restores the terminal; a panic restores it too (a panic hook installed
//! once), and so does a termination signal (SIGTERM, SIGHUP): the reader thread sees it
//! within 50 ms, restores the terminal and ends the process as the signal's default
//! action would (a second signal ends it at once). Without a terminal on stdin it fails
//! at once rather than wait for keys that cannot come.

use crate::event::{InputEvent, Key};
use crossterm::event::{self, Event, KeyCode, KeyEvent, KeyEventKind, KeyModifiers};
use std::io::IsTerminal;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::Sender;
use std::thread::JoinHandle;
use std::time::Duration;

/// Why an input device could not be opened.
#[derive(Debug, thiserror::Error)]
pub enum DeviceError {
    /// stdin is not a terminal: no keys can be read.
    #[error(
        "stdin is not a terminal: the keyboard operator needs one (for tests and automation, \
         `--operator script:FILE`)"
    )]
    NotATerminal,
    /// The terminal refused raw mode.
    #[error("terminal: {0}")]
    Terminal(#[from] std::io::Error),
    /// The leader pose stream's socket could not be opened.
    #[error("leader pose stream on udp {listen}: {source}")]
    PoseStream {
        /// `[teleop.udp] listen`.
        listen: String,
        /// What binding it said.
        source: std::io::Error,
    },
    /// The leader pose stream's key file could not be read (or is unsafe, or not a key).
    #[error("leader pose stream on udp {listen}: {source}")]
    PoseKey {
        /// `[teleop.udp] listen`.
        listen: String,
        /// Why the key was refused.
        source: host_core::session::KeyError,
    },
    /// No gamepad: the library failed, or none is connected.
    #[error("gamepad: {0}")]
    Gamepad(String),
}

/// The running keyboard reader.
pub struct Keyboard {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
    signals: Vec<signal_hook::SigId>,
}

/// The termination signals that restore the terminal first.
const TERMINATING: [i32; 2] = [signal_hook::consts::SIGTERM, signal_hook::consts::SIGHUP];

/// Registers `TERMINATING`: the first sets its flag, a second (the flag set) runs the
/// default action at once. On an error, nothing stays registered.
fn watch_signals(flags: &[Arc<AtomicBool>]) -> std::io::Result<Vec<signal_hook::SigId>> {
    let mut ids = Vec::new();
    for (signal, flag) in TERMINATING.iter().zip(flags) {
        let registered = signal_hook::flag::register_conditional_default(*signal, Arc::clone(flag))
            .and_then(|a| {
                ids.push(a);
                signal_hook::flag::register(*signal, Arc::clone(flag))
            });
        match registered {
            Ok(b) => ids.push(b),
            Err(e) => {
                for id in ids {
                    signal_hook::low_level::unregister(id);
                }
                return Err(e);
            }
        }
    }
    Ok(ids)
}

/// Restores the terminal before the default panic message, once installed.
fn install_panic_hook() {
    static HOOK: std::sync::Once = std::sync::Once::new();
    HOOK.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            let _ = crossterm::terminal::disable_raw_mode();
            previous(info);
        }));
    });
}

/// Raw mode turns off output processing: turns it back on (newline starts a line).
fn keep_output_processing() -> std::io::Result<()> {
    use rustix::termios::{OptionalActions, OutputModes, tcgetattr, tcsetattr};
    let stdin = std::io::stdin();
    let mut modes = tcgetattr(&stdin)?;
    modes.output_modes |= OutputModes::OPOST | OutputModes::ONLCR;
    tcsetattr(&stdin, OptionalActions::Now, &modes)?;
    Ok(())
}

/// The key a terminal key event stands for (`None`: not one the mapping names).
pub fn key_of(event: &KeyEvent) -> Option<Key> {
    if event.kind == KeyEventKind::Release {
        return None;
    }
    match event.code {
        KeyCode::Char('c') if event.modifiers.contains(KeyModifiers::CONTROL) => {
            Some(Key::Interrupt)
        }
        KeyCode::Char(c) => Some(Key::Char(c.to_ascii_lowercase())),
        KeyCode::Enter => Some(Key::Enter),
        KeyCode::Esc => Some(Key::Esc),
        KeyCode::Backspace => Some(Key::Backspace),
        KeyCode::Tab => Some(Key::Tab),
        _ => None,
    }
}

impl Keyboard {
    /// Raw mode on, and a thread sending each key press to `events`.
    pub fn start(events: Sender<InputEvent>) -> Result<Self, DeviceError> {
        if !std::io::stdin().is_terminal() {
            return Err(DeviceError::NotATerminal);
        }
        install_panic_hook();
        crossterm::terminal::enable_raw_mode()?;
        if let Err(e) = keep_output_processing() {
            let _ = crossterm::terminal::disable_raw_mode();
            return Err(e.into());
        }
        let stop = Arc::new(AtomicBool::new(false));
        let flag = Arc::clone(&stop);
        let raised: Vec<Arc<AtomicBool>> = TERMINATING
            .iter()
            .map(|_| Arc::new(AtomicBool::new(false)))
            .collect();
        let signals = match watch_signals(&raised) {
            Ok(ids) => ids,
            Err(e) => {
                let _ = crossterm::terminal::disable_raw_mode();
                return Err(e.into());
            }
        };
        let thread = std::thread::spawn(move || {
            while !flag.load(Ordering::Relaxed) {
                if let Some(i) = raised.iter().position(|r| r.load(Ordering::SeqCst)) {
                    let _ = crossterm::terminal::disable_raw_mode();
                    let _ = signal_hook::low_level::emulate_default_handler(TERMINATING[i]);
                }
                match event::poll(Duration::from_millis(50)) {
                    Ok(false) => {}
                    Ok(true) => match event::read() {
                        Ok(Event::Key(k)) => {
                            if let Some(key) = key_of(&k)
                                && events.send(InputEvent::Key(key)).is_err()
                            {
                                break;
                            }
                        }
                        Ok(_) => {}
                        // The reader stays to watch the signals; no keys come meanwhile.
                        Err(_) => std::thread::sleep(Duration::from_millis(50)),
                    },
                    Err(_) => std::thread::sleep(Duration::from_millis(50)),
                }
            }
        });
        Ok(Self {
            stop,
            thread: Some(thread),
            signals,
        })
    }
}

impl Drop for Keyboard {
    fn drop(&mut self) {
        // The signals' default actions again.
        for id in self.signals.drain(..) {
            signal_hook::low_level::unregister(id);
        }
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        let _ = crossterm::terminal::disable_raw_mode();
    }
}
