//! Bring-up over the control port: requests with retries, acknowledgements matched, the
//! sensor configured for p2m.

use super::*;

/// The control channel: requests with retries, acknowledgements matched by sequence number
/// and command, from the sensor's address only.
pub struct Commander {
    sock: UdpSocket,
    to: SocketAddr,
    sensor_ip: Ipv4Addr,
    seq: u32,
    timeout: Duration,
    attempts: u32,
    /// Control datagrams ignored (wrong source, malformed, unmatched).
    pub ignored: u64,
}

impl Commander {
    /// Binds the host command port.
    ///
    /// # Errors
    /// [`LivoxError::Io`] if the port is taken.
    pub fn new(cfg: &LivoxConfig) -> Result<Self, LivoxError> {
        let sock = bind(SocketAddr::from((cfg.host_ip, cfg.host_cmd_port)), "command port")?;
        sock.set_broadcast(true).map_err(|e| LivoxError::Io("broadcast".into(), e))?;
        Ok(Commander {
            sock,
            to: SocketAddr::from((cfg.sensor_ip, cfg.sensor_cmd_port)),
            sensor_ip: cfg.sensor_ip,
            seq: 0,
            timeout: Duration::from_millis(cfg.ack_timeout_ms.max(1)),
            attempts: cfg.attempts.max(1),
            ignored: 0,
        })
    }

    /// Sends `cmd_id` with `data` to `to` (or the sensor's command port) until an
    /// acknowledgement arrives; each attempt has a new sequence number (1..=65535).
    ///
    /// # Errors
    /// [`LivoxError::NoAnswer`] after every attempt.
    pub fn request(
        &mut self,
        what: &'static str,
        cmd_id: u16,
        data: &[u8],
        to: Option<SocketAddr>,
    ) -> Result<Vec<u8>, LivoxError> {
        let to = to.unwrap_or(self.to);
        let mut buf = [0u8; wire::CONTROL_MAX_LEN];
        let mut rx = [0u8; 2048];
        for attempt in 0..self.attempts {
            self.seq = self.seq % 65535 + 1;
            let n = wire::write_control(&mut buf, self.seq, cmd_id, FrameKind::Request, 0, data)
                .map_err(|_| LivoxError::NotReady(format!("{what}: request too long")))?;
            if attempt > 0 {
                tracing::warn!(target: "p2m::livox", "no acknowledgement of {what}; attempt {}", attempt + 1);
            }
            self.sock
                .send_to(&buf[..n], to)
                .map_err(|e| LivoxError::Io(format!("send {what}"), e))?;
            let deadline = Instant::now() + self.timeout;
            while Instant::now() < deadline {
                let (m, from) = match self.sock.recv_from(&mut rx) {
                    Ok(x) => x,
                    Err(e)
                        if matches!(
                            e.kind(),
                            std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                        ) =>
                    {
                        continue
                    }
                    Err(e) => return Err(LivoxError::Io(format!("receive {what}"), e)),
                };
                let ok_src = matches!(from, SocketAddr::V4(a) if *a.ip() == self.sensor_ip);
                let f = match ControlFrame::new_checked(&rx[..m]) {
                    Ok(f) if ok_src => f,
                    _ => {
                        self.ignored += 1;
                        continue;
                    }
                };
                if f.kind() == FrameKind::Ack && f.cmd_id() == cmd_id && f.seq() == self.seq {
                    return Ok(f.data().to_vec());
                }
                self.ignored += 1;
            }
        }
        Err(LivoxError::NoAnswer(what))
    }

    /// Writes key-values; returns whether the sensor needs a reboot for them.
    ///
    /// # Errors
    /// No answer, or a refusal naming the key.
    pub fn configure(
        &mut self,
        what: &'static str,
        kv: &[(u16, &[u8])],
    ) -> Result<bool, LivoxError> {
        let ack = self.request(what, cmd::CONFIGURE, &wire::kv_payload(kv), None)?;
        let (code, key) = wire::configure_ack(&ack).map_err(|_| LivoxError::NoAnswer(what))?;
        match code {
            0 => Ok(false),
            0x21 => Ok(true),
            _ => Err(LivoxError::Refused { what, code, key }),
        }
    }

    /// Reads keys.
    ///
    /// # Errors
    /// No answer, a refusal, or a malformed answer.
    pub fn inquire(&mut self, keys: &[u16]) -> Result<Vec<(u16, Vec<u8>)>, LivoxError> {
        let ack = self.request("an inquiry", cmd::INQUIRE, &wire::inquire_payload(keys), None)?;
        let (code, entries) = wire::inquire_ack_entries(&ack)
            .map_err(|_| LivoxError::NotReady("malformed inquiry answer".into()))?;
        if code != 0 {
            return Err(LivoxError::Refused { what: "an inquiry", code, key: keys[0] });
        }
        entries
            .map(|e| e.map(|(k, v)| (k, v.to_vec())))
            .collect::<Result<_, _>>()
            .map_err(|_| LivoxError::NotReady("malformed inquiry answer".into()))
    }
}

/// Brings the sensor up (spec 5.8): discovery, firmware type and serial, the three stream
/// destinations, Cartesian-high points, non-repetitive scan, IMU on, sampling.
///
/// # Errors
/// A [`LivoxError`] naming the step.
pub fn bring_up(cfg: &LivoxConfig) -> Result<SensorInfo, LivoxError> {
    let mut c = Commander::new(cfg)?;
    if cfg.discovery {
        let ack =
            c.request("discovery", cmd::DISCOVERY, &[], Some(SocketAddr::V4(cfg.discovery_addr)))?;
        let d = wire::Discovery::parse(&ack)
            .map_err(|_| LivoxError::NotReady("malformed discovery answer".into()))?;
        if d.ret_code != 0 || d.dev_type != wire::DEV_TYPE_MID360 {
            return Err(LivoxError::NotReady(format!(
                "discovery: device type {} (return code {}), not a Mid-360 ({})",
                d.dev_type,
                d.ret_code,
                wire::DEV_TYPE_MID360
            )));
        }
        if d.ip != cfg.sensor_ip {
            return Err(LivoxError::NotReady(format!(
                "discovery: the sensor reports address {}, the configuration says {}",
                d.ip, cfg.sensor_ip
            )));
        }
        tracing::info!(target: "p2m::livox", "discovered Mid-360 {} at {}:{}", d.serial, d.ip, d.cmd_port);
        c.to = SocketAddr::from((d.ip, d.cmd_port));
    }
    let info = c.inquire(&[key::FW_TYPE, key::SN])?;
    let get = |k: u16| info.iter().find(|e| e.0 == k).map(|e| e.1.clone());
    match get(key::FW_TYPE).as_deref() {
        Some([1]) => {}
        other => {
            return Err(LivoxError::NotReady(format!(
                "the sensor runs its loader, not its application firmware (FW_TYPE {other:?})"
            )))
        }
    }
    let serial = get(key::SN)
        .map(|s| String::from_utf8_lossy(&s).trim_end_matches('\0').to_string())
        .unwrap_or_default();
    let h = cfg.host_ip;
    let mut reboot = c.configure(
        "the stream destinations",
        &[
            (key::STATE_INFO_HOST, &wire::host_ipcfg(h, cfg.host_push_port, SENSOR_PUSH_PORT)),
            (key::POINTCLOUD_HOST, &wire::host_ipcfg(h, cfg.host_point_port, SENSOR_POINT_PORT)),
            (key::IMU_HOST, &wire::host_ipcfg(h, cfg.host_imu_port, SENSOR_IMU_PORT)),
        ],
    )?;
    reboot |= c.configure(
        "the point format and work mode",
        &[
            (key::PCL_DATA_TYPE, &[DataType::CartesianHigh.byte()]),
            (key::PATTERN_MODE, &[0]),
            (key::IMU_DATA_EN, &[1]),
            (key::WORK_TGT_MODE, &[1]),
        ],
    )?;
    tracing::info!(target: "p2m::livox", "Mid-360 {serial} configured: points to {h}:{}, IMU to {h}:{}", cfg.host_point_port, cfg.host_imu_port);
    Ok(SensorInfo { serial, needs_reboot: reboot })
}
