//! A PTP/IP responder server: one [`CameraResponder`] behind one TCP port, for tests and
//! for checking interoperability with libgphoto2: `gphoto2 --port ptpip:127.0.0.1` on the
//! default port 15740, `ptpip:127.0.0.1:PORT:PORT` on another (libgphoto2 2.5.30 opens the
//! event connection on 15740 unless a second port is given).
//!
//! It accepts a command connection (InitCommandRequest → InitCommandAck with a connection
//! number) and then the event connection that names that number, on the same port, as
//! libgphoto2's `ptp_ptpip_connect` opens them. A new command connection takes the camera
//! over: the previous session is closed, as a camera does when its initiator goes away.
//! Commands are handled in order; a data phase goes out as StartData, Data packets of
//! [`ServerConfig::data_packet_size`], and an EndData; events go out on the event
//! connection after the response. The camera work runs on a blocking thread, so a slow
//! frame render does not stall the runtime. Its identity is neutral: the responder's
//! DeviceInfo has VendorExtensionID 0, and the name in the ack is [`ServerConfig::name`]
//! (a Manufacturer containing "Canon" or "Nikon" switches libgphoto2 into that vendor's
//! code paths, `camlibs/ptp2/library.c`; docs/hardware.md, "PTP/IP").
//!
//! The server is bounded: it listens on 127.0.0.1 (an ephemeral port unless told
//! otherwise) and stops itself after [`ServerConfig::lifetime`], or when dropped.
//! Misbehaviour for tests is queued with [`PtpIpServer::inject`].

use std::collections::{HashMap, VecDeque};
use std::net::SocketAddr;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{mpsc, watch};
use tokio::task::JoinSet;
use tracing::{debug, warn};

use super::codec::{Command, Event, EventCode, OperationCode, Response, ResponseCode, TransactionId};
use super::ptpip::{DataPhaseInfo, Packet, PacketStream};
use super::responder::{CameraResponder, Reply};
use super::transport::TransportError;

/// How the server identifies itself and frames data.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ServerConfig {
    /// The responder name in InitCommandAck.
    pub name: String,
    /// The responder GUID in InitCommandAck.
    pub guid: [u8; 16],
    /// Payload bytes per Data packet sent.
    pub data_packet_size: usize,
    /// The longest packet accepted from the initiator.
    pub max_packet: u32,
    /// The longest host-to-device data phase accepted.
    pub max_data_out: u64,
    /// The server stops itself this long after it started.
    pub lifetime: Duration,
    /// How long a new connection may take to send its first packet.
    pub init_timeout: Duration,
}

impl Default for ServerConfig {
    fn default() -> ServerConfig {
        ServerConfig {
            name: "paintdome camera".to_string(),
            guid: *b"paintdome-camera",
            data_packet_size: 256 * 1024,
            max_packet: 64 << 20,
            max_data_out: 64 << 20,
            lifetime: Duration::from_secs(120),
            init_timeout: Duration::from_secs(5),
        }
    }
}

/// A misbehaviour of the device, for one command.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ServerFault {
    /// Answer DeviceBusy without running the operation.
    Busy,
    /// Run the operation and never answer.
    NoResponse,
    /// Send the first `after` payload bytes of the data phase, then wait `stall` (or until
    /// the host cancels the transaction) before the rest. A Cancel ends the phase with
    /// TransactionCanceled.
    StallData { after: usize, stall: Duration },
    /// Answer with the transaction id shifted by this much.
    ShiftTransaction(u32),
    /// Send the response twice; the second copy is stale for the next transaction.
    DuplicateResponse,
    /// Raise the operation's events but not its CaptureComplete.
    DropCaptureComplete,
    /// Send a packet of an unknown type (0x77) in place of the reply.
    UnknownPacket,
    /// Send a CmdResponse too short to hold its fields in place of the reply.
    TruncatedResponse,
}

/// What the server saw, for tests.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum ServerLog {
    /// A command connection was accepted, with its connection number.
    Connected(u32),
    Command(OperationCode, TransactionId),
    Cancel(TransactionId),
}

/// State shared by the accept loop and the connections.
struct Shared {
    camera: Arc<Mutex<CameraResponder>>,
    faults: Mutex<Vec<(Option<OperationCode>, ServerFault)>>,
    log: Mutex<Vec<ServerLog>>,
    sessions: Mutex<Sessions>,
    config: ServerConfig,
}

#[derive(Default)]
struct Sessions {
    /// The command connection that owns the camera.
    current: Option<u32>,
    next_connection: u32,
    /// Event queues of command connections whose event connection has not attached yet.
    waiting_events: HashMap<u32, mpsc::UnboundedReceiver<Event>>,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // Every update under these locks is a single step: a poisoned lock is still consistent.
    m.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

impl Shared {
    fn take_fault(&self, operation: OperationCode) -> Option<ServerFault> {
        let mut faults = lock(&self.faults);
        let i = faults
            .iter()
            .position(|(op, _)| op.is_none_or(|op| op == operation))?;
        Some(faults.remove(i).1)
    }

    fn log(&self, entry: ServerLog) {
        lock(&self.log).push(entry);
    }

    fn is_current(&self, connection: u32) -> bool {
        lock(&self.sessions).current == Some(connection)
    }
}

/// A running PTP/IP responder. Dropping it stops it.
pub struct PtpIpServer {
    address: SocketAddr,
    shared: Arc<Shared>,
    stop: watch::Sender<bool>,
    task: tokio::task::JoinHandle<()>,
}

impl PtpIpServer {
    /// Serves `camera` on 127.0.0.1, on an ephemeral port.
    pub async fn bind(camera: CameraResponder, config: ServerConfig) -> std::io::Result<PtpIpServer> {
        PtpIpServer::bind_to(SocketAddr::from(([127, 0, 0, 1], 0)), camera, config).await
    }

    /// Serves `camera` on `address`.
    pub async fn bind_to(
        address: SocketAddr,
        camera: CameraResponder,
        config: ServerConfig,
    ) -> std::io::Result<PtpIpServer> {
        let listener = TcpListener::bind(address).await?;
        let address = listener.local_addr()?;
        let shared = Arc::new(Shared {
            camera: Arc::new(Mutex::new(camera)),
            faults: Mutex::new(Vec::new()),
            log: Mutex::new(Vec::new()),
            sessions: Mutex::new(Sessions::default()),
            config,
        });
        let (stop, stopped) = watch::channel(false);
        let task = tokio::spawn(accept_loop(listener, Arc::clone(&shared), stopped));
        Ok(PtpIpServer {
            address,
            shared,
            stop,
            task,
        })
    }

    pub fn local_addr(&self) -> SocketAddr {
        self.address
    }

    /// The camera, shared with the server.
    pub fn camera(&self) -> Arc<Mutex<CameraResponder>> {
        Arc::clone(&self.shared.camera)
    }

    /// Runs `f` on the camera.
    pub fn with_camera<R>(&self, f: impl FnOnce(&mut CameraResponder) -> R) -> R {
        f(&mut lock(&self.shared.camera))
    }

    /// Queues `count` faults for the next commands of `operation` (`None`: any operation).
    pub fn inject(&self, operation: Option<OperationCode>, fault: ServerFault, count: usize) {
        lock(&self.shared.faults).extend(std::iter::repeat_n((operation, fault), count));
    }

    /// Everything the server saw, in order.
    pub fn log(&self) -> Vec<ServerLog> {
        lock(&self.shared.log).clone()
    }

    /// The commands received, in order.
    pub fn commands(&self) -> Vec<(OperationCode, TransactionId)> {
        self.log()
            .into_iter()
            .filter_map(|e| match e {
                ServerLog::Command(op, tid) => Some((op, tid)),
                _ => None,
            })
            .collect()
    }

    /// Whether the server still runs (its lifetime has not run out).
    pub fn is_running(&self) -> bool {
        !self.task.is_finished()
    }

    /// Stops the server and waits for it.
    pub async fn shutdown(mut self) {
        let _ = self.stop.send(true);
        let _ = (&mut self.task).await;
    }

    /// Waits until the server stops by itself.
    pub async fn finished(&mut self) {
        let _ = (&mut self.task).await;
    }
}

impl Drop for PtpIpServer {
    fn drop(&mut self) {
        let _ = self.stop.send(true);
        self.task.abort();
    }
}

async fn accept_loop(listener: TcpListener, shared: Arc<Shared>, mut stopped: watch::Receiver<bool>) {
    let deadline = tokio::time::Instant::now() + shared.config.lifetime;
    // Dropping the set when the loop ends aborts every connection.
    let mut connections = JoinSet::new();
    loop {
        tokio::select! {
            _ = tokio::time::sleep_until(deadline) => break,
            _ = stopped.changed() => break,
            Some(_) = connections.join_next(), if !connections.is_empty() => {}
            accepted = listener.accept() => match accepted {
                Ok((stream, peer)) => {
                    debug!(%peer, "PTP/IP connection");
                    let _ = stream.set_nodelay(true);
                    connections.spawn(serve_connection(stream, Arc::clone(&shared)));
                }
                Err(e) => warn!(error = %e, "PTP/IP accept failed"),
            },
        }
    }
    debug!("PTP/IP server stopped");
}

/// Reads the first packet and serves the connection as command or event connection.
async fn serve_connection(stream: TcpStream, shared: Arc<Shared>) {
    let mut stream = PacketStream::new(stream, shared.config.max_packet);
    let first = tokio::time::timeout(shared.config.init_timeout, stream.read_packet()).await;
    let result = match first {
        Ok(Ok(Packet::InitCommandRequest { name, .. })) => {
            debug!(initiator = %name, "InitCommandRequest");
            serve_commands(stream, &shared).await
        }
        Ok(Ok(Packet::InitEventRequest { connection })) => serve_events(stream, &shared, connection).await,
        Ok(Ok(other)) => {
            warn!(packet = %other.kind(), "PTP/IP connection opened with an unexpected packet");
            let _ = stream.write_packet(&Packet::InitFail { reason: 0 }).await;
            Ok(())
        }
        Ok(Err(e)) => Err(e),
        Err(_) => Err(TransportError::Timeout),
    };
    match result {
        Ok(()) | Err(TransportError::Disconnected) => {}
        Err(e) => debug!(error = %e, "PTP/IP connection ended"),
    }
}

async fn serve_events(
    mut stream: PacketStream<TcpStream>,
    shared: &Shared,
    connection: u32,
) -> Result<(), TransportError> {
    let queue = lock(&shared.sessions).waiting_events.remove(&connection);
    let Some(mut events) = queue else {
        warn!(connection, "InitEventRequest for an unknown connection");
        return stream.write_packet(&Packet::InitFail { reason: 0 }).await;
    };
    stream.write_packet(&Packet::InitEventAck).await?;
    loop {
        tokio::select! {
            event = events.recv() => match event {
                Some(event) => stream.write_packet(&Packet::Event(event)).await?,
                // The command connection ended.
                None => return Ok(()),
            },
            packet = stream.read_packet() => match packet? {
                Packet::ProbeRequest => stream.write_packet(&Packet::ProbeResponse).await?,
                other => debug!(packet = %other.kind(), "ignored on the event connection"),
            },
        }
    }
}

/// A command connection: it owns the camera until it ends or a newer one takes over.
struct CommandSession<'a> {
    stream: PacketStream<TcpStream>,
    shared: &'a Shared,
    connection: u32,
    events: mpsc::UnboundedSender<Event>,
    /// Packets read while a data phase was stalled, handled next.
    pending: VecDeque<Packet>,
}

async fn serve_commands(stream: PacketStream<TcpStream>, shared: &Shared) -> Result<(), TransportError> {
    let (events, queue) = mpsc::unbounded_channel();
    let connection = {
        let mut s = lock(&shared.sessions);
        s.next_connection += 1;
        let connection = s.next_connection;
        if let Some(old) = s.current.replace(connection) {
            debug!(old, connection, "a new initiator takes the camera over");
            s.waiting_events.remove(&old);
        }
        s.waiting_events.insert(connection, queue);
        connection
    };
    lock(&shared.camera).reset();
    shared.log(ServerLog::Connected(connection));
    let mut session = CommandSession {
        stream,
        shared,
        connection,
        events,
        pending: VecDeque::new(),
    };
    let ack = Packet::InitCommandAck {
        connection,
        guid: shared.config.guid,
        name: shared.config.name.clone(),
        version: None,
    };
    session.stream.write_packet(&ack).await?;
    let result = session.run().await;
    // The link is gone: the camera closes its session, unless a newer one took it.
    let mut s = lock(&shared.sessions);
    if s.current == Some(connection) {
        s.current = None;
        s.waiting_events.remove(&connection);
        lock(&shared.camera).reset();
    }
    result
}

/// The outcome of sending a data phase.
enum Sent {
    All,
    Cancelled,
}

impl CommandSession<'_> {
    async fn next_packet(&mut self) -> Result<Packet, TransportError> {
        match self.pending.pop_front() {
            Some(p) => Ok(p),
            None => self.stream.read_packet().await,
        }
    }

    async fn run(&mut self) -> Result<(), TransportError> {
        loop {
            let packet = self.next_packet().await?;
            if !self.shared.is_current(self.connection) {
                return Ok(());
            }
            match packet {
                Packet::CmdRequest { data_phase, command } => {
                    self.shared
                        .log(ServerLog::Command(command.code, command.transaction));
                    let data =
                        if data_phase == DataPhaseInfo::Out || CameraResponder::takes_data(command.code) {
                            Some(self.receive_data_out(command.transaction).await?)
                        } else {
                            None
                        };
                    self.process(command, data).await?;
                }
                Packet::Cancel { transaction } => {
                    self.shared.log(ServerLog::Cancel(transaction));
                    lock(&self.shared.camera).cancel(transaction);
                }
                Packet::ProbeRequest => self.stream.write_packet(&Packet::ProbeResponse).await?,
                other => debug!(packet = %other.kind(), "ignored on the command connection"),
            }
        }
    }

    /// StartData, then Data packets up to an EndData.
    async fn receive_data_out(&mut self, transaction: TransactionId) -> Result<Vec<u8>, TransportError> {
        let max = self.shared.config.max_data_out;
        let total = match self.next_packet().await? {
            Packet::StartData {
                transaction: t,
                total_len,
            } if t == transaction => total_len,
            other => {
                return Err(TransportError::Protocol(format!(
                    "{} where the data phase of {transaction} should start",
                    other.kind()
                )));
            }
        };
        if total > max {
            return Err(TransportError::Protocol(format!(
                "data phase of {total} bytes, at most {max} accepted"
            )));
        }
        let mut data = Vec::new();
        loop {
            let (t, payload, last) = match self.next_packet().await? {
                Packet::Data { transaction, payload } => (transaction, payload, false),
                Packet::EndData { transaction, payload } => (transaction, payload, true),
                other => {
                    return Err(TransportError::Protocol(format!(
                        "{} inside the data phase of {transaction}",
                        other.kind()
                    )));
                }
            };
            if t != transaction || (data.len() + payload.len()) as u64 > total {
                return Err(TransportError::Protocol(format!(
                    "data packet of {t}, {} bytes, in the {total}-byte phase of {transaction}",
                    payload.len()
                )));
            }
            data.extend_from_slice(&payload);
            if last {
                return Ok(data);
            }
        }
    }

    async fn respond(&mut self, response: Response) -> Result<(), TransportError> {
        self.stream.write_packet(&Packet::CmdResponse(response)).await
    }

    async fn process(&mut self, command: Command, data: Option<Vec<u8>>) -> Result<(), TransportError> {
        let tid = command.transaction;
        let fault = self.shared.take_fault(command.code);
        if fault == Some(ServerFault::Busy) {
            let busy = Response {
                code: ResponseCode::DEVICE_BUSY,
                transaction: tid,
                params: Default::default(),
            };
            return self.respond(busy).await;
        }
        let camera = Arc::clone(&self.shared.camera);
        let reply = tokio::task::spawn_blocking(move || lock(&camera).handle(&command, data.as_deref()))
            .await
            .map_err(|e| TransportError::Io(format!("camera task failed: {e}")))?;
        let Reply {
            data: reply_data,
            mut response,
            events,
        } = reply;
        match fault {
            Some(ServerFault::NoResponse) => return Ok(()),
            Some(ServerFault::UnknownPacket) => {
                return self
                    .stream
                    .write_raw(&[12, 0, 0, 0, 0x77, 0, 0, 0, 0, 0, 0, 0])
                    .await;
            }
            Some(ServerFault::TruncatedResponse) => {
                return self
                    .stream
                    .write_raw(&[11, 0, 0, 0, 7, 0, 0, 0, 1, 0x20, 0])
                    .await;
            }
            _ => {}
        }
        if let Some(payload) = reply_data {
            let stall = match fault {
                Some(ServerFault::StallData { after, stall }) => Some((after, stall)),
                _ => None,
            };
            if let Sent::Cancelled = self.send_data_in(tid, &payload, stall).await? {
                let cancelled = Response {
                    code: ResponseCode::TRANSACTION_CANCELED,
                    transaction: tid,
                    params: Default::default(),
                };
                return self.respond(cancelled).await;
            }
        }
        if let Some(ServerFault::ShiftTransaction(by)) = fault {
            response.transaction = TransactionId(response.transaction.0.wrapping_add(by));
        }
        self.respond(response).await?;
        if fault == Some(ServerFault::DuplicateResponse) {
            self.respond(response).await?;
        }
        for event in events {
            if fault == Some(ServerFault::DropCaptureComplete) && event.code == EventCode::CAPTURE_COMPLETE {
                continue;
            }
            // Without an event connection the events are lost, as on a camera.
            let _ = self.events.send(event);
        }
        Ok(())
    }

    /// StartData, Data packets, EndData; with a stall after `after` bytes that a Cancel
    /// of the transaction cuts short.
    async fn send_data_in(
        &mut self,
        transaction: TransactionId,
        payload: &[u8],
        stall: Option<(usize, Duration)>,
    ) -> Result<Sent, TransportError> {
        let start = Packet::StartData {
            transaction,
            total_len: payload.len() as u64,
        };
        self.stream.write_packet(&start).await?;
        let size = self.shared.config.data_packet_size.max(1);
        let mut sent = 0usize;
        let mut stall = stall;
        loop {
            let mut end = (sent + size).min(payload.len());
            if let Some((after, _)) = stall {
                if after > sent && after < end {
                    end = after;
                }
            }
            let chunk = payload[sent..end].to_vec();
            let packet = if end == payload.len() {
                Packet::EndData {
                    transaction,
                    payload: chunk,
                }
            } else {
                Packet::Data {
                    transaction,
                    payload: chunk,
                }
            };
            self.stream.write_packet(&packet).await?;
            sent = end;
            if sent == payload.len() {
                return Ok(Sent::All);
            }
            if let Some((after, pause)) = stall {
                if sent >= after {
                    stall = None;
                    if self.stall_until_cancel(transaction, pause).await? {
                        return Ok(Sent::Cancelled);
                    }
                }
            }
        }
    }

    /// Waits `pause`, reading packets meanwhile; true if the host cancelled `transaction`.
    async fn stall_until_cancel(
        &mut self,
        transaction: TransactionId,
        pause: Duration,
    ) -> Result<bool, TransportError> {
        let until = tokio::time::Instant::now() + pause;
        loop {
            tokio::select! {
                _ = tokio::time::sleep_until(until) => return Ok(false),
                packet = self.stream.read_packet() => match packet? {
                    Packet::Cancel { transaction: t } => {
                        self.shared.log(ServerLog::Cancel(t));
                        lock(&self.shared.camera).cancel(t);
                        if t == transaction {
                            return Ok(true);
                        }
                    }
                    other => self.pending.push_back(other),
                },
            }
        }
    }
}
