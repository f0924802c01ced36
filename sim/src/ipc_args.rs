//! The command-line flags that pick a LAMP namespace and the iceoryx2 isolation, shared
//! by `lamp-sim publish`, `lamp-sim plan` and the end-to-end test helper processes.

use lamp_client::IpcSettings;

/// Where to attach: namespace, iceoryx2 file prefix and root folder.
#[derive(Debug, Clone, clap::Args)]
pub struct IpcArgs {
    /// LAMP namespace.
    #[arg(long, default_value = lamp_shared::DEFAULT_NAMESPACE)]
    pub namespace: String,
    /// iceoryx2 file prefix.
    #[arg(long)]
    pub iceoryx_prefix: Option<String>,
    /// iceoryx2 root folder.
    #[arg(long)]
    pub iceoryx_root: Option<String>,
}

impl IpcArgs {
    /// The client settings.
    pub fn settings(&self) -> IpcSettings {
        IpcSettings {
            namespace: self.namespace.clone(),
            iceoryx_prefix: self.iceoryx_prefix.clone(),
            iceoryx_root: self.iceoryx_root.clone(),
        }
    }
}
