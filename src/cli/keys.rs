//! `eapshape keys`: API keys, made and revoked on the database the servers
//! use (no server needs to run). A new key is printed once, alone on the
//! last line of the output, so a script can take it with `tail -n 1`; the
//! database keeps only its hash.

use clap::{Args, Subcommand};

use super::CliError;
use crate::error::InputError;
use crate::storage::Store;
use crate::tenant::{check_tenant_name, key_hash, NewKey, Tenant};

/// What to do with keys, and on which database.
#[derive(Debug, Args)]
pub struct KeysArgs {
    #[command(subcommand)]
    command: KeysCommand,
    /// The database the servers use.
    #[arg(
        long,
        env = "DATABASE_URL",
        default_value = "sqlite://eapshape.db",
        global = true
    )]
    database_url: String,
}

#[derive(Debug, Subcommand)]
enum KeysCommand {
    /// Make a key for a tenant (created by its first key) and print it.
    Create {
        /// The tenant: 1-64 letters, digits, '-', '_' or '.'.
        #[arg(long)]
        tenant: String,
    },
    /// List every key: id, tenant, when made, when revoked (never secrets).
    List,
    /// Revoke a key by its id: requests with it are refused from now on.
    Revoke {
        /// The key's id (as `list` shows it).
        id: String,
    },
}

pub(super) fn run(args: KeysArgs) -> Result<(), CliError> {
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| CliError::Server(format!("starting the async runtime: {e}")))?;
    runtime.block_on(async {
        let store = Store::open(&args.database_url)
            .await
            .map_err(|e| CliError::Server(format!("database: {e}")))?;
        let db = |e: crate::storage::StoreError| CliError::Server(format!("database: {e}"));
        let outcome = match args.command {
            KeysCommand::Create { tenant } => {
                check_tenant_name(&tenant).map_err(|m| InputError::invalid("--tenant", m))?;
                let key = NewKey::generate();
                store
                    .insert_key(&key.id, &Tenant::named(&tenant), &key_hash(&key.key))
                    .await
                    .map_err(db)?;
                println!(
                    "created key {} for tenant {tenant}; it is shown only now:",
                    key.id
                );
                println!("{}", key.key);
                Ok(())
            }
            KeysCommand::List => {
                println!("id\ttenant\tcreated_at_ms\trevoked_at_ms");
                for k in store.keys().await.map_err(db)? {
                    let revoked = k.revoked_at_ms.map_or("-".to_string(), |t| t.to_string());
                    println!("{}\t{}\t{}\t{revoked}", k.id, k.tenant, k.created_at_ms);
                }
                Ok(())
            }
            KeysCommand::Revoke { id } => {
                if store.revoke_key(&id).await.map_err(db)? {
                    println!("revoked key {id}");
                    Ok(())
                } else {
                    Err(InputError::invalid("id", format!("no key {id:?} in force")).into())
                }
            }
        };
        store.close().await;
        outcome
    })
}
